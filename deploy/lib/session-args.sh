# Shared by deploy/local-session.sh and deploy/two-site.sh (sourced): the options both take,
# their defaults, their checks and where their binaries come from.
#
#   session_defaults ROOT          sets duration out profile config source_spec timing
#                                  reset_after build bin_dir report to their defaults
#   session_option "$@"            takes one shared option from the front of "$@": returns 0
#                                  and sets session_shift to the words it used, or returns 1
#   session_check NAME             checks the values (NAME prefixes the errors) and makes
#                                  profile and config absolute
#   session_make_out ROOT PREFIX   creates out (default ROOT/runs/PREFIX<timestamp>) and
#                                  makes it absolute
#   session_binaries NAME ROOT     builds in release unless told not to, sets bin to the
#                                  directory of the three binaries and checks they are there

session_defaults() {
  duration=60
  out=""
  profile="$1/configs/netem/default-session.toml"
  config="$1/configs/patient.toml"
  source_spec="scripted"
  timing="rate"
  reset_after=2
  build=1
  bin_dir=""
  report=1
}

session_option() {
  session_shift=2
  case "$1" in
    --duration) duration="$2" ;;
    --out) out="$2" ;;
    --profile) profile="$2" ;;
    --config) config="$2" ;;
    --source) source_spec="$2" ;;
    --timing) timing="$2" ;;
    --reset-after) reset_after="$2" ;;
    --bin-dir) bin_dir="$2"; build=0 ;;
    --no-build) build=0; session_shift=1 ;;
    --no-report) report=0; session_shift=1 ;;
    *) return 1 ;;
  esac
  if (( session_shift == 2 && $# < 2 )); then
    echo "session: $1 needs a value (see --help)" >&2
    exit 2
  fi
}

session_check() {
  local name="$1"
  [[ "$duration" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "$name: --duration must be a number of seconds, got '$duration'" >&2; exit 2; }
  [[ "$reset_after" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "$name: --reset-after must be a number of seconds, got '$reset_after'" >&2; exit 2; }
  [[ "$timing" == rate || "$timing" == recorded ]] || { echo "$name: --timing must be rate or recorded, got '$timing'" >&2; exit 2; }
  [[ -f "$profile" ]] || { echo "$name: profile '$profile' not found" >&2; exit 2; }
  [[ -f "$config" ]] || { echo "$name: patient config '$config' not found" >&2; exit 2; }
  # Nodes may run in another directory: the files they are given must not depend on this one.
  profile="$(cd "$(dirname "$profile")" && pwd)/$(basename "$profile")"
  config="$(cd "$(dirname "$config")" && pwd)/$(basename "$config")"
}

session_make_out() {
  [[ -n "$out" ]] || out="$1/runs/$2$(date +%Y%m%d-%H%M%S)"
  mkdir -p "$out"
  out="$(cd "$out" && pwd)"
}

session_binaries() {
  local name="$1" root="$2" b
  if [[ $build -eq 1 ]]; then
    echo "$name: building (release)…" >&2
    (cd "$root" && cargo build --release --quiet -p patient-side -p netem-relay -p master-console)
  fi
  bin="${bin_dir:-${CARGO_TARGET_DIR:-$root/target}/release}"
  [[ -d "$bin" ]] || { echo "$name: binary directory '$bin' not found" >&2; exit 2; }
  bin="$(cd "$bin" && pwd)"
  for b in patient-side netem-relay master-console; do
    [[ -x "$bin/$b" ]] || { echo "$name: $bin/$b missing (drop --no-build, or build it: cargo build --release)" >&2; exit 1; }
  done
}
