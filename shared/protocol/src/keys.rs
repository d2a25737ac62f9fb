//! Zenoh key expressions of every stream, parameterised by the session id.
//!
//! ```text
//! teleop/<session>/console/cmd        surgeon commands as sent by the console (relay input)
//! teleop/<session>/patient/cmd        surgeon commands as delivered to the patient (relay output)
//! teleop/<session>/patient/feedback   robot feedback, 100 Hz
//! teleop/<session>/patient/mode       mode events
//! teleop/<session>/patient/mp         the recognized motion primitive per arm, JSON
//! teleop/<session>/patient/status     the patient's live status for dashboards, JSON, 20 Hz
//! teleop/<session>/console/status     the console's live status (round trips), JSON, 2 Hz
//! teleop/<session>/console/reset      surgeon reset requests
//! teleop/<session>/console/abort      surgeon aborts of the autonomy (Long-Term Recovery)
//! teleop/<session>/netem/stats        relay statistics, JSON, once a second
//! ```
//!
//! Without a relay, point the patient at `console/cmd` (`patient-side --direct`).

/// The keys of one session.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionKeys {
    pub console_cmd: String,
    pub patient_cmd: String,
    pub feedback: String,
    pub mode: String,
    pub recognized_mp: String,
    pub reset: String,
    pub abort: String,
    pub netem_stats: String,
    /// [`crate::status::PatientStatus`].
    pub patient_status: String,
    /// [`crate::status::ConsoleStatus`].
    pub console_status: String,
}

impl SessionKeys {
    pub fn new(session_id: u32) -> Self {
        let p = format!("teleop/{session_id}");
        Self {
            console_cmd: format!("{p}/console/cmd"),
            patient_cmd: format!("{p}/patient/cmd"),
            feedback: format!("{p}/patient/feedback"),
            mode: format!("{p}/patient/mode"),
            recognized_mp: format!("{p}/patient/mp"),
            reset: format!("{p}/console/reset"),
            abort: format!("{p}/console/abort"),
            netem_stats: format!("{p}/netem/stats"),
            patient_status: format!("{p}/patient/status"),
            console_status: format!("{p}/console/status"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_distinct_and_carry_the_session() {
        let k = SessionKeys::new(42);
        let all = [
            &k.console_cmd,
            &k.patient_cmd,
            &k.feedback,
            &k.mode,
            &k.recognized_mp,
            &k.reset,
            &k.abort,
            &k.netem_stats,
            &k.patient_status,
            &k.console_status,
        ];
        for (i, a) in all.iter().enumerate() {
            assert!(a.starts_with("teleop/42/"));
            for b in &all[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_ne!(SessionKeys::new(1).console_cmd, SessionKeys::new(2).console_cmd);
    }
}
