//! Loader for the packet log of the public QoS study's network emulator (NetFI): the console
//! stream as the emulator received it, packet by packet, with its receive times.
//!
//! The file is one LZ4 frame. Inside, records follow one another:
//!
//! ```text
//! u64 BE  receive time, ns since the Unix epoch
//! u16 BE  payload length
//! u8      dropped flag (1: the emulator dropped this packet)
//! [u8]    payload
//! ```
//!
//! A console payload is 124 bytes, little-endian, `<IIIiiiiiiddddddddiiiiii` in Python's
//! `struct` notation:
//!
//! | field | type | what |
//! |---|---|---|
//! | `sequence`, `packet_type`, `version` | u32 | `packet_type` 0 is a console command |
//! | `delx0 delx1 dely0 dely1 delz0 delz1` | i32 | position increments of arm 0 and 1, counts |
//! | `Qx0 Qx1 Qy0 Qy1 Qz0 Qz1` | f64 | rotation increments (Euler x, y, z), rotation units |
//! | `Qw0 Qw1` | f64 | always 1.0 in the study's logs; not read |
//! | `buttonstate0 buttonstate1` | i32 | equal to the grasp readings in the study's logs; not read |
//! | `grasp0 grasp1` | i32 | absolute grasper readings, counts |
//! | `surgeon_mode` | i32 | 1 while the clutch pedal is engaged |
//! | `checksum` | i32 | `sequence + Σ del + grasp0 + grasp1 + surgeon_mode` (wrapping) |
//!
//! These are the console-CSV packet's values ([`crate::console_csv`]) in binary: the same
//! counts, converted by the same [`ConsoleCsvScale`] (`[console_csv]` in
//! `configs/console.toml`), so one session logged both ways loads to the same motion. The
//! checksum rule is not documented by the study; it is what holds for every packet of its
//! shipped log, so a mismatch is counted ([`NetfiLogCounts`]) and the packet kept: the
//! values are range-checked as the CSV's are.
//!
//! The emulator logs what the console sent, so a packet it marked dropped is still the
//! surgeon's motion and is kept (and counted); records of another length or packet type are
//! skipped and counted. A cut frame, a record cut short, a receive time that goes back or a
//! value out of range is an error naming the file, the record and its byte offset in the
//! decompressed stream.

use std::io::Read;
use std::path::Path;

use nalgebra::Vector3;
use serde::Serialize;

use crate::compass::DataError;
use crate::console_csv::{ConsoleCsvScale, ConsolePacket, ConsoleSession, COLUMNS, MAX_DEVICE_COUNT};
use teleop_protocol::wire::ARM_COUNT;

/// Bytes of a record's header: receive time, payload length, dropped flag.
pub const RECORD_HEADER_BYTES: usize = 11;
/// Bytes of a console command payload.
pub const CONSOLE_PAYLOAD_BYTES: usize = 124;
/// `packet_type` of a console command.
pub const CONSOLE_PACKET_TYPE: u32 = 0;

/// What the loader counted beside the packets it kept.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct NetfiLogCounts {
    /// Records read (every length and type).
    pub records: u64,
    /// Console packets the emulator marked dropped (kept: they are the surgeon's motion).
    pub marked_dropped: u64,
    /// Console packets whose checksum does not follow the rule above (kept).
    pub checksum_mismatches: u64,
    /// Records of another payload length or packet type (skipped).
    pub skipped_other: u64,
    /// Sequence numbers missing between consecutive console packets (each gap's size − 1
    /// summed); a packet whose number is not above the one before counts in `seq_not_rising`.
    pub seq_missing: u64,
    pub seq_not_rising: u64,
}

/// A packet log: the session (times from the first record kept) and the counts.
#[derive(Clone, Debug)]
pub struct NetfiLog {
    pub session: ConsoleSession,
    pub counts: NetfiLogCounts,
}

/// The fields of one console payload, as logged.
struct RawPacket {
    seq: u32,
    packet_type: u32,
    /// `[arm][axis]`, counts.
    delta_position: [[i32; 3]; ARM_COUNT],
    /// `[arm][axis]`, rotation units.
    delta_rotation: [[f64; 3]; ARM_COUNT],
    grasp: [i32; ARM_COUNT],
    surgeon_mode: i32,
    checksum: i32,
}

impl RawPacket {
    fn decode(p: &[u8; CONSOLE_PAYLOAD_BYTES]) -> Self {
        let u32_at = |i: usize| u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
        let i32_at = |i: usize| u32_at(i) as i32;
        let f64_at = |i: usize| f64::from_le_bytes(std::array::from_fn(|k| p[i + k]));
        // del{x,y,z}{0,1} from byte 12, interleaved by arm; Q{x,y,z}{0,1} from byte 36.
        let delta_position = std::array::from_fn(|arm| std::array::from_fn(|axis| i32_at(12 + 4 * (2 * axis + arm))));
        let delta_rotation = std::array::from_fn(|arm| std::array::from_fn(|axis| f64_at(36 + 8 * (2 * axis + arm))));
        // Qw0, Qw1 at 84 and 92; buttonstate0, 1 at 100 and 104.
        Self {
            seq: u32_at(0),
            packet_type: u32_at(4),
            delta_position,
            delta_rotation,
            grasp: [i32_at(108), i32_at(112)],
            surgeon_mode: i32_at(116),
            checksum: i32_at(120),
        }
    }

    fn checksum_holds(&self) -> bool {
        let sum = self.delta_position.iter().flatten().fold(self.seq as i32, |s, &d| s.wrapping_add(d));
        let sum = self.grasp.iter().fold(sum, |s, &g| s.wrapping_add(g)).wrapping_add(self.surgeon_mode);
        sum == self.checksum
    }

    /// The packet in SI units at `time_s`, or what is out of range.
    fn to_packet(&self, time_s: f64, scale: &ConsoleCsvScale) -> Result<ConsolePacket, String> {
        let rotation_finite = self.delta_rotation.iter().flatten().all(|r| r.is_finite());
        if !rotation_finite {
            return Err("a rotation increment is not finite".into());
        }
        let counts = self.delta_position.iter().flatten().map(|&d| d as f64);
        let values = counts.chain(self.delta_rotation.iter().flatten().copied()).chain(self.grasp.map(f64::from));
        if let Some(v) = values.into_iter().find(|v| v.abs() > MAX_DEVICE_COUNT) {
            return Err(format!("a value of {v} is beyond {MAX_DEVICE_COUNT} device units"));
        }
        let mut p = ConsolePacket {
            time_s,
            seq: u64::from(self.seq),
            delta_position_m: [Vector3::zeros(); ARM_COUNT],
            delta_rotation_rad: [Vector3::zeros(); ARM_COUNT],
            gripper_rad: [0.0; ARM_COUNT],
            pedal_engaged: self.surgeon_mode != 0,
        };
        for a in 0..ARM_COUNT {
            p.delta_position_m[a] = scale.position_m(self.delta_position[a].map(f64::from));
            p.delta_rotation_rad[a] = scale.rotation_rad(self.delta_rotation[a]);
            p.gripper_rad[a] = f64::from(self.grasp[a]) * scale.gripper_rad_per_unit;
        }
        Ok(p)
    }
}

/// Reads exactly `buf.len()` bytes; `Ok(false)` at a clean end (no byte read).
fn read_record_part(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<bool> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) if filled == 0 => return Ok(false),
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(true)
}

/// Parses a decompressed record stream; `path` names the file in errors.
pub fn parse_netfi_records(mut r: impl Read, path: &Path, scale: &ConsoleCsvScale) -> Result<NetfiLog, DataError> {
    scale.validate().map_err(DataError::Scale)?;
    let mut counts = NetfiLogCounts::default();
    let mut packets: Vec<ConsolePacket> = Vec::new();
    let (mut t0_ns, mut last_ns, mut last_seq) = (None::<u64>, 0u64, None::<u32>);
    let mut offset = 0u64;
    let mut header = [0u8; RECORD_HEADER_BYTES];
    loop {
        let (record, at) = (counts.records + 1, offset);
        let err = move |message: String| DataError::Record { path: path.into(), record, offset: at, message };
        let more = read_record_part(&mut r, &mut header).map_err(|e| err(format!("header: {e}")))?;
        if !more {
            break;
        }
        let time_ns = u64::from_be_bytes(std::array::from_fn(|k| header[k]));
        let len = usize::from(u16::from_be_bytes([header[8], header[9]]));
        let mut payload = vec![0u8; len];
        if !read_record_part(&mut r, &mut payload).map_err(|e| err(format!("payload of {len} bytes: {e}")))? && len > 0
        {
            return Err(err(format!("the stream ends before the payload of {len} bytes")));
        }
        counts.records += 1;
        offset += (RECORD_HEADER_BYTES + len) as u64;
        let raw = <[u8; CONSOLE_PAYLOAD_BYTES]>::try_from(payload.as_slice()).ok().map(|b| RawPacket::decode(&b));
        let Some(raw) = raw.filter(|p| p.packet_type == CONSOLE_PACKET_TYPE) else {
            counts.skipped_other += 1;
            continue;
        };
        if time_ns < last_ns {
            return Err(err(format!("the receive time goes back by {} ns", last_ns - time_ns)));
        }
        last_ns = time_ns;
        let origin_ns = *t0_ns.get_or_insert(time_ns);
        counts.marked_dropped += u64::from(header[10] != 0);
        counts.checksum_mismatches += u64::from(!raw.checksum_holds());
        match last_seq {
            Some(prev) if raw.seq > prev => counts.seq_missing += u64::from(raw.seq - prev - 1),
            Some(_) => counts.seq_not_rising += 1,
            None => {}
        }
        last_seq = Some(raw.seq);
        packets.push(raw.to_packet((time_ns - origin_ns) as f64 * 1e-9, scale).map_err(err)?);
    }
    let Some(t0_ns) = t0_ns else {
        return Err(DataError::Empty { path: path.into() });
    };
    let session = ConsoleSession { path: path.into(), packets, start_unix_s: t0_ns as f64 * 1e-9 };
    Ok(NetfiLog { session, counts })
}

/// Reads a packet log: one LZ4 frame of records.
pub fn load_netfi_log(path: &Path, scale: &ConsoleCsvScale) -> Result<NetfiLog, DataError> {
    let file = std::fs::File::open(path).map_err(|source| DataError::Io { path: path.into(), source })?;
    let frame = lz4_flex::frame::FrameDecoder::new(std::io::BufReader::new(file));
    parse_netfi_records(frame, path, scale)
}

/// Writes `records` as a packet log (one LZ4 frame): the loader's inverse, for tests and
/// synthetic demonstrations. Times are ns since the Unix epoch; `dropped` marks packets as
/// the emulator would.
pub fn write_netfi_log(records: &[NetfiRecord]) -> std::io::Result<Vec<u8>> {
    use std::io::Write;
    let mut out = lz4_flex::frame::FrameEncoder::new(Vec::new());
    for r in records {
        out.write_all(&r.time_ns.to_be_bytes())?;
        out.write_all(&(CONSOLE_PAYLOAD_BYTES as u16).to_be_bytes())?;
        out.write_all(&[u8::from(r.dropped)])?;
        out.write_all(&r.payload())?;
    }
    out.finish().map_err(std::io::Error::other)
}

/// The rows of a console-CSV text ([`crate::console_csv`]) as packet-log records of the same
/// counts, received at the rows' time stamps and numbered from 1: one session in both forms,
/// for tests and demonstrations. Columns are found by name.
pub fn netfi_records_from_csv(text: &str, path: &Path) -> Result<Vec<NetfiRecord>, DataError> {
    let mut lines = text.lines().enumerate();
    let header: Vec<&str> = lines.next().map(|(_, l)| l.split(',').map(str::trim).collect()).unwrap_or_default();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).ok_or_else(|| DataError::Parse {
            path: path.into(),
            line: 1,
            message: format!("missing column `{name}`"),
        })
    };
    // The CSV form's columns (`console_csv::COLUMNS`): time, sequence, per arm three position
    // and three rotation increments, the two graspers, the pedal.
    let name = |k: usize| col(COLUMNS[k]);
    let pos: Vec<usize> = (0..ARM_COUNT * 3).map(|i| name(2 + 6 * (i / 3) + i % 3)).collect::<Result<_, _>>()?;
    let rot: Vec<usize> = (0..ARM_COUNT * 3).map(|i| name(5 + 6 * (i / 3) + i % 3)).collect::<Result<_, _>>()?;
    let (time, grasp, pedal) = (name(0)?, [name(14)?, name(15)?], name(16)?);
    let mut records = Vec::new();
    for (idx, line) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let num = |c: usize| -> Result<f64, DataError> {
            let bad = || DataError::Parse {
                path: path.into(),
                line: idx + 1,
                message: format!("field {} is not a number", c + 1),
            };
            fields.get(c).and_then(|f| f.parse::<f64>().ok()).filter(|v| v.is_finite()).ok_or_else(bad)
        };
        let mut r = NetfiRecord {
            time_ns: (num(time)? * 1e9).round() as u64,
            seq: records.len() as u32 + 1,
            ..NetfiRecord::default()
        };
        for a in 0..ARM_COUNT {
            for i in 0..3 {
                r.delta_position[a][i] = num(pos[3 * a + i])? as i32;
                r.delta_rotation[a][i] = num(rot[3 * a + i])?;
            }
            r.grasp[a] = num(grasp[a])? as i32;
        }
        r.surgeon_mode = num(pedal)? as i32;
        records.push(r);
    }
    Ok(records)
}

/// Re-times `records` as a shared medium delivering in slots would (SYNTHETIC timing, for
/// tests and demonstrations): each record arrives at the end of the `slot_ns` period it was
/// received in, the records of one slot `spacing_ns` apart.
pub fn deliver_in_slots(records: &mut [NetfiRecord], slot_ns: u64, spacing_ns: u64) {
    let (mut slot_end, mut in_slot) = (0u64, 0u64);
    for r in records {
        let end = r.time_ns.div_ceil(slot_ns.max(1)) * slot_ns.max(1);
        in_slot = if end == slot_end { in_slot + 1 } else { 0 };
        slot_end = end;
        r.time_ns = end + in_slot * spacing_ns;
    }
}

/// One console packet as logged, in counts (see [`write_netfi_log`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NetfiRecord {
    pub time_ns: u64,
    pub dropped: bool,
    pub seq: u32,
    /// `[arm][axis]`, counts.
    pub delta_position: [[i32; 3]; ARM_COUNT],
    /// `[arm][axis]`, rotation units.
    pub delta_rotation: [[f64; 3]; ARM_COUNT],
    pub grasp: [i32; ARM_COUNT],
    pub surgeon_mode: i32,
}

impl NetfiRecord {
    /// The 124-byte payload, with its checksum.
    pub fn payload(&self) -> [u8; CONSOLE_PAYLOAD_BYTES] {
        let mut p = [0u8; CONSOLE_PAYLOAD_BYTES];
        let mut put = |at: usize, bytes: &[u8]| p[at..at + bytes.len()].copy_from_slice(bytes);
        put(0, &self.seq.to_le_bytes());
        let mut checksum = self.seq as i32;
        for arm in 0..ARM_COUNT {
            for axis in 0..3 {
                put(12 + 4 * (2 * axis + arm), &self.delta_position[arm][axis].to_le_bytes());
                put(36 + 8 * (2 * axis + arm), &self.delta_rotation[arm][axis].to_le_bytes());
                checksum = checksum.wrapping_add(self.delta_position[arm][axis]);
            }
            put(84 + 8 * arm, &1.0f64.to_le_bytes());
            put(100 + 4 * arm, &self.grasp[arm].to_le_bytes());
            put(108 + 4 * arm, &self.grasp[arm].to_le_bytes());
            checksum = checksum.wrapping_add(self.grasp[arm]);
        }
        put(116, &self.surgeon_mode.to_le_bytes());
        put(120, &checksum.wrapping_add(self.surgeon_mode).to_le_bytes());
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(seq: u32, time_ns: u64) -> NetfiRecord {
        NetfiRecord { time_ns, seq, surgeon_mode: 1, ..NetfiRecord::default() }
    }

    fn load(bytes: &[u8]) -> Result<NetfiLog, DataError> {
        let frame = lz4_flex::frame::FrameDecoder::new(bytes);
        parse_netfi_records(frame, Path::new("log.bin"), &ConsoleCsvScale::default())
    }

    #[test]
    fn a_known_motion_comes_out_in_metres_and_radians() {
        // Arm 1 moves 1 000 counts along logged y in 100 packets of 10 counts (10 mm at
        // 0.01 mm per count), turns 50 logged x units (10° at 0.2° each, which the study's
        // robot side applies about its y) and closes its grasper to 800 counts.
        let mut records: Vec<NetfiRecord> =
            (0..=100).map(|k| record(7 + k, 1_700_000_000_000_000_000 + u64::from(k) * 2_000_000)).collect();
        for r in &mut records[1..] {
            r.delta_position[1] = [0, 10, 0];
            r.grasp = [0, 800];
        }
        for r in &mut records[1..=50] {
            r.delta_rotation[1] = [1.0, 0.0, 0.0];
        }
        let log = load(&write_netfi_log(&records).unwrap()).unwrap();
        assert_eq!(log.counts, NetfiLogCounts { records: 101, ..NetfiLogCounts::default() });
        let s = &log.session;
        assert_eq!((s.packets.len(), s.packets[0].seq, s.packets[100].seq), (101, 7, 107));
        assert!((s.packets[100].time_s - 0.2).abs() < 1e-12 && (s.start_unix_s - 1.7e9).abs() < 1e-3);
        let end = s.integrated_poses(true)[100][1];
        assert!((end.position_m - Vector3::new(0.0, 0.010, 0.0)).norm() < 1e-12, "{:?}", end.position_m);
        let (roll, pitch, yaw) = end.orientation.euler_angles();
        assert!(
            roll.abs() < 1e-9 && (pitch - 10f64.to_radians()).abs() < 1e-9 && yaw.abs() < 1e-9,
            "{roll} {pitch} {yaw}"
        );
        assert!((end.gripper_rad - 0.8).abs() < 1e-12);
    }

    #[test]
    fn the_x_and_z_positions_are_negated_and_arm_0_is_first() {
        let mut r = record(1, 5);
        r.delta_position = [[3, 0, -4], [0, 0, 0]];
        let log = load(&write_netfi_log(&[r]).unwrap()).unwrap();
        let p = log.session.packets[0];
        assert!((p.delta_position_m[0] - Vector3::new(-3e-5, 0.0, 4e-5)).norm() < 1e-15);
        assert_eq!(p.delta_position_m[1], Vector3::zeros());
    }

    #[test]
    fn slots_deliver_their_records_together_at_their_end() {
        let mut records: Vec<NetfiRecord> = [1, 3, 5, 6, 7, 13].iter().map(|&ms| record(0, ms * 1_000_000)).collect();
        deliver_in_slots(&mut records, 6_000_000, 20_000);
        let times: Vec<u64> = records.iter().map(|r| r.time_ns / 1_000).collect();
        assert_eq!(times, [6_000, 6_020, 6_040, 6_060, 12_000, 18_000]);
    }

    #[test]
    fn dropped_marks_bad_checksums_gaps_and_other_records_are_counted() {
        let mut records = [record(1, 10), record(2, 20), record(5, 30), record(4, 40)];
        records[1].dropped = true;
        let mut bytes = Vec::new();
        for (k, r) in records.iter().enumerate() {
            bytes.extend(r.time_ns.to_be_bytes());
            let mut payload = r.payload().to_vec();
            if k == 2 {
                payload[120] ^= 1;
            }
            bytes.extend((payload.len() as u16).to_be_bytes());
            bytes.push(u8::from(r.dropped));
            bytes.extend(payload);
        }
        // A record of another kind: 3 bytes of payload.
        bytes.extend([0, 0, 0, 0, 0, 0, 0, 50, 0, 3, 0, 9, 9, 9]);
        let log = parse_netfi_records(bytes.as_slice(), Path::new("log.bin"), &ConsoleCsvScale::default()).unwrap();
        let want = NetfiLogCounts {
            records: 5,
            marked_dropped: 1,
            checksum_mismatches: 1,
            skipped_other: 1,
            seq_missing: 2,
            seq_not_rising: 1,
        };
        assert_eq!((log.counts, log.session.packets.len()), (want, 4));
    }

    #[test]
    fn bad_logs_name_the_file_the_record_and_the_offset() {
        let good = write_netfi_log(&[record(1, 100), record(2, 200)]).unwrap();
        let raw = |rs: &[NetfiRecord]| {
            let mut v = Vec::new();
            lz4_flex::frame::FrameDecoder::new(write_netfi_log(rs).unwrap().as_slice()).read_to_end(&mut v).unwrap();
            v
        };
        let mut huge = record(2, 200);
        huge.delta_position[0][0] = 2_000_000;
        let mut nan = record(2, 200);
        nan.delta_rotation[1][2] = f64::NAN;
        let cut = raw(&[record(1, 100), record(2, 200)]);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (raw(&[record(1, 100), huge]), "record 2 (byte 135)"),
            (raw(&[record(1, 100), nan]), "not finite"),
            (raw(&[record(1, 200), record(2, 100)]), "goes back by 100 ns"),
            (cut[..cut.len() - 10].to_vec(), "payload of 124 bytes"),
            (cut[..140].to_vec(), "record 2 (byte 135): header"),
        ];
        for (bytes, want) in cases {
            let e =
                parse_netfi_records(bytes.as_slice(), Path::new("log.bin"), &ConsoleCsvScale::default()).unwrap_err();
            let e = e.to_string();
            assert!(e.starts_with("log.bin: record") && e.contains(want), "{e}");
        }
        let e = load(&good[..good.len() - 5]).unwrap_err().to_string();
        assert!(e.contains("log.bin: record"), "{e}");
        let e = parse_netfi_records(&[][..], Path::new("log.bin"), &ConsoleCsvScale::default()).unwrap_err();
        assert!(matches!(e, DataError::Empty { .. }));
    }
}
