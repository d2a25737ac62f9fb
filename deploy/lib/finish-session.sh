# Shared by deploy/local-session.sh and deploy/two-site.sh (sourced): the end of a session.
#
#   finish_session BIN_DIR OUT_DIR WRITE_REPORT(0|1)
#
# Checks that the nodes left their files in OUT_DIR, writes OUT_DIR/summary.json (patient-side
# summarize) and, when asked, OUT_DIR/report.html (patient-side report), and prints the summary.

finish_session() {
  local bin="$1" out="$2" report="$3" f
  for f in patient-summary.json relay-stats.json console-stats.json session.mcap; do
    [[ -s "$out/$f" ]] || { echo "session: $out/$f missing; see the logs in $out" >&2; exit 1; }
  done

  "$bin/patient-side" summarize --patient-mcap "$out/session.mcap" --patient-summary "$out/patient-summary.json" \
    --console-mcap "$out/console.mcap" --console-summary "$out/console-stats.json" \
    --relay-stats "$out/relay-stats.json" --out "$out/summary.json" >/dev/null
  if [[ $report -eq 1 ]]; then
    "$bin/patient-side" report "$out" >/dev/null 2>"$out/report.log" \
      || { echo "session: the report failed; see $out/report.log" >&2; exit 1; }
  fi

  python3 - "$out/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
p = s["packets"]
print(f"session summary ({sys.argv[1]})")
print(f"  packets: sent {p['sent']}, dropped {p['dropped']} (loss {p['dropped_loss']}, outage {p['dropped_outage']}), delivered {p['delivered']}, received by patient {p['patient_received']}")
print("  time in mode (s): " + ", ".join(f"{k} {v:.2f}" for k, v in s["time_in_mode_s"].items()))
tr = s["mode_transitions"]
key = [t for t in tr if not (t["from"] == "teleoperation" and t["to"] == "short_term_recovery") and not (t["from"] == "short_term_recovery" and t["to"] == "teleoperation")]
print(f"  mode transitions: {len(tr)} ({sum(1 for t in tr if t['to'] == 'short_term_recovery')} short-term recoveries); outside short bursts:")
for t in key:
    print(f"    {t['time_s']:8.3f} s  {t['from']} -> {t['to']}  ({t['reason']})")
print(f"  modes visited: {', '.join(s['modes_visited'])}")
r = s["reset"]
print(f"  resets sent {r['resets_sent']}, received {r['resets_received']}; E-Stop left only by reset: {r['estop_left_only_by_reset']}")
rmse = s["position_rmse_mm"]
print(f"  position RMSE vs commanded path (teleoperation + short-term): {rmse:.3f} mm" if rmse is not None else "  position RMSE: n/a")
lt = s.get("long_term") or {}
if lt.get("episodes"):
    plan = lt.get("plan") or {}
    steps = " > ".join(f"{x['mp']} ({x['model']})" for x in plan.get("steps", []))
    why = plan.get("fallback_reason")
    print(f"  long-term recovery ({lt.get('kind')}): {steps or 'no step'}" + (f"; fell back: {why}" if why else ""))
    if lt.get("safe_state_reached") is not None:
        failed = ", ".join(lt.get("failed") or []) or "none"
        t = lt.get("time_to_safe_state_s")
        print(f"  safe state reached: {lt['safe_state_reached']} (failed criteria: {failed})" + (f" after {t:.1f} s" if t is not None else ""))
rec = s.get("recognition")
if rec and rec["all"]["accuracy"] is not None:
    t = rec["teleoperation"]["accuracy"]
    print(f"  live MP recognition vs the console's labels: accuracy {rec['all']['accuracy']:.3f} over {rec['all']['scored']} arm-frames"
          + (f", {t:.3f} in teleoperation" if t is not None else ""))
else:
    print("  live MP recognition: none (recognizer off, or an unlabelled source)")
PY
  if [[ $report -eq 1 ]]; then echo "  report: $out/report.html"; fi
}
