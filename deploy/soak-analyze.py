#!/usr/bin/env python3
"""Reads a soak folder (deploy/soak.sh) and writes soak.json and soak.md beside it.

- Resident memory: each node's first, last and largest RSS, and its slope after warm-up
  (least squares over the samples after --warmup-s, KiB per hour; goal < 100 KiB/h).
- Timing: the patient's control loop and robot PD loop (their `loop_timing` in the exit
  summary: wake-up latency and deadline misses, a wake a whole period late), the relay's
  release error and late releases (>= 1 ms), beside cyclictest's wake-up latency at the same
  period on the same machine in the same run.
- Packet accounting: every command the console sent is delivered to the patient or dropped
  by the relay with a cause; anything else is unaccounted.
"""
import argparse
import csv
import json
import os
import sys


def slope_kb_per_h(ts, ys):
    n = len(ts)
    if n < 3:
        return None
    mt, my = sum(ts) / n, sum(ys) / n
    var = sum((t - mt) ** 2 for t in ts)
    if var == 0:
        return None
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / var * 3600.0


def rss_report(path, warmup_s):
    rows = list(csv.DictReader(open(path)))
    out = {}
    for node in ("patient", "relay", "console"):
        pts = [(float(r["t_s"]), float(r[f"{node}_kb"])) for r in rows if r[f"{node}_kb"]]
        if not pts:
            out[node] = None
            continue
        after = [(t, y) for t, y in pts if t >= warmup_s]
        out[node] = {
            "samples": len(pts),
            "first_kb": pts[0][1],
            "last_kb": pts[-1][1],
            "max_kb": max(y for _, y in pts),
            "samples_after_warmup": len(after),
            "slope_after_warmup_kb_per_h": slope_kb_per_h([t for t, _ in after], [y for _, y in after]),
        }
    return out


def cyclictest_report(path, period_us):
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return None
    t = json.load(open(path))["thread"]["0"]
    hist = {int(k): v for k, v in t["histogram"].items()}
    in_hist = sum(hist.values())
    overflows = max(0, t["cycles"] - in_hist)

    def pct(q):
        rank, seen = max(1, int(t["cycles"] * q + 0.999999)), 0
        for us in sorted(hist):
            seen += hist[us]
            if seen >= rank:
                return us
        return t["max"]

    return {
        "period_us": period_us,
        "iterations": t["cycles"],
        "deadline_misses": sum(v for us, v in hist.items() if us >= period_us) + overflows,
        "wake_latency_us": {"p50": pct(0.5), "p90": pct(0.9), "p99": pct(0.99), "max": t["max"], "mean": t["avg"]},
    }


def accounting(summary, relay, console, patient):
    p = summary["packets"]
    sent = p["sent"]
    relay_received = relay["received"]
    dropped = relay["dropped"]
    delivered = relay["delivered"]
    published = relay["published"]
    lost_no_subscriber = relay["published_without_subscriber"]
    publish_errors = relay["publish_errors"]
    received = p["patient_received"]
    held_at_exit = delivered - published
    rows = {
        "console_sent": sent,
        "console_sent_without_subscriber": console.get("sent_without_subscriber"),
        "relay_received": relay_received,
        "relay_dropped_by_cause": relay["drops_by_cause"],
        "relay_delivered": delivered,
        "relay_published": published,
        "relay_held_at_exit": held_at_exit,
        "relay_published_without_subscriber": lost_no_subscriber,
        "relay_publish_errors": publish_errors,
        "patient_received": received,
        "patient_records_dropped": patient.get("records_dropped"),
        "patient_inputs_undelivered": patient.get("inputs_undelivered"),
    }
    # Console -> relay: what the console put and the relay did not get.
    rows["unaccounted_console_to_relay"] = sent - relay_received
    # Relay: every packet it got is delivered (maybe duplicated) or dropped with a cause.
    duplicates = relay.get("duplicated", 0) or 0
    rows["unaccounted_in_relay"] = relay_received + duplicates - delivered - dropped
    # Relay -> patient: published and not received (the patient's recording keeps every
    # command it received). A put while no subscriber matched is a known cause (the relay's
    # matching status can lag a subscriber that just came, so such a put may still arrive).
    not_received = published - publish_errors - received
    rows["relay_to_patient_lost"] = not_received
    rows["unaccounted_relay_to_patient"] = max(0, not_received - lost_no_subscriber) + max(0, -not_received)
    rows["unaccounted"] = sum(abs(rows[k]) for k in ("unaccounted_console_to_relay", "unaccounted_in_relay", "unaccounted_relay_to_patient"))
    return rows


def fmt(v, nd=1):
    return "n/a" if v is None else (f"{v:,.{nd}f}" if isinstance(v, float) else f"{v:,}")


def markdown(r):
    lines = [f"# Soak: {r['duration_s']:.0f} s at {r['rate_hz']:g} Hz, control period {r['period_us']} µs", ""]
    lines += ["| node | first KiB | last KiB | max KiB | slope after warm-up (KiB/h) |", "|---|---|---|---|---|"]
    for node, v in r["rss"].items():
        if v:
            lines.append(f"| {node} | {fmt(v['first_kb'], 0)} | {fmt(v['last_kb'], 0)} | {fmt(v['max_kb'], 0)} | {fmt(v['slope_after_warmup_kb_per_h'])} |")
    lines += ["", f"Warm-up left out of the slope: the first {r['warmup_s']:.0f} s.", ""]
    lines += ["| loop | iterations | deadline misses | wake latency p50 / p90 / p99 / max (µs) |", "|---|---|---|---|"]
    for name, t in r["timing"].items():
        if t:
            w = t["wake_latency_us"]
            lines.append(f"| {name} | {fmt(t['iterations'])} | {fmt(t['deadline_misses'])} | {fmt(w['p50'], 0)} / {fmt(w['p90'], 0)} / {fmt(w['p99'], 0)} / {fmt(w['max'], 0)} |")
    rel = r["relay_release"]
    e = rel["release_error_us"]
    lines += ["", f"Relay release error p50 / p90 / p99 / max: {fmt(e['p50'], 0)} / {fmt(e['p90'], 0)} / {fmt(e['p99'], 0)} / {fmt(e['max'], 0)} µs over {fmt(e['count'])} delayed packets; released ≥ 1 ms late: {fmt(rel['released_late'])}.", ""]
    a = r["packets"]
    lines += ["| packets | count |", "|---|---|"]
    for k, v in a.items():
        lines.append(f"| {k} | {json.dumps(v) if isinstance(v, dict) else fmt(v)} |")
    lines.append("")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", required=True)
    ap.add_argument("--warmup-s", type=float, required=True)
    ap.add_argument("--period-us", type=int, required=True)
    ap.add_argument("--rate-hz", type=float, required=True)
    a = ap.parse_args()
    d = a.dir
    load = lambda name: json.load(open(os.path.join(d, "session", name)))
    summary, patient, relay, console = (load(n) for n in ("summary.json", "patient-summary.json", "relay-stats.json", "console-stats.json"))
    lt = patient.get("loop_timing", {})
    r = {
        "duration_s": patient["duration_s"],
        "rate_hz": a.rate_hz,
        "period_us": a.period_us,
        "warmup_s": a.warmup_s,
        "rss": rss_report(os.path.join(d, "rss.csv"), a.warmup_s),
        "timing": {
            "patient control loop": lt.get("control"),
            "patient robot PD loop": lt.get("robot_pd"),
            "cyclictest (same period, same run)": cyclictest_report(os.path.join(d, "cyclictest.json"), a.period_us),
        },
        "relay_release": {"release_error_us": relay["release_error_us"], "released_late": relay.get("released_late")},
        "packets": accounting(summary, relay, console, patient),
        "modes_visited": summary["modes_visited"],
        "rss_kb_start_end": [patient.get("rss_kb_start"), patient.get("rss_kb_end")],
    }
    json.dump(r, open(os.path.join(d, "soak.json"), "w"), indent=2)
    md = markdown(r)
    open(os.path.join(d, "soak.md"), "w").write(md)
    print(md)
    return 0 if r["packets"]["unaccounted"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
