#!/usr/bin/env bash
# The first GPU session as one command. $OUT gets two files, rewritten after every stage so that a
# run cut off at the tool's limit keeps what it did: summary.txt (docs/benchmarks.md quotes it) and
# logs.tar.gz (every stage's log and JUnit XML, and the numbers the tests write).
#
#   1. here, where pip and apt reach their registries:  bash benchmark/gpu_wheels.sh
#      (wheels, a trimmed dm_control and Debian's GL loaders into .whl/, about 31 MB: the carry)
#   2. on the GPU machine, with the device tool (one call):
#      run(command="bash benchmark/gpu_session.sh", carry=[".whl"], timeout_s=600)
#   CPU dry run (a typo fails here, not on the GPU's minutes), and a planted hang in one stage:
#      GPU_SESSION_DRY_RUN=1 bash benchmark/gpu_session.sh
#      GPU_SESSION_DRY_RUN=1 GPU_SESSION_BREAK=3_strict bash benchmark/gpu_session.sh
#      GPU_SESSION_DRY_RUN=1 GPU_SESSION_BREAK=3_strict:test bash benchmark/gpu_session.sh  # inside a test
#      GPU_SESSION_DRY_RUN=1 GPU_SESSION_BREAK=0_setup bash benchmark/gpu_session.sh  # in the setup
#
# Each step has a hard cap: `timeout` sends SIGTERM, and SIGKILL 5 s later (the training loops only
# note a SIGTERM, so a process stuck in a CUDA call would hold the command to the tool's limit).
# Worst case, every step hanging to its SIGKILL: setup 30 + machine query 15 + EGL check 15, stages
# 1-4 at 75 + 2 x 40 + 60 + 3 x 40 (each update-speed row its own cap), 5 s more per cap: 440 s, under
# 7.5 minutes; the optional part (--no-torch-deterministic, --compile rows) only runs within 420 s.
# The summary is written before the setup and after every step. Without the carried .whl/ the
# session stops at once and says what to carry. A skipped test in a GPU stage counts as a failure
# (SCALEAC_REQUIRE_RENDERING=1 too); pytest names each test as it starts (-v) and, with the carried
# pytest-timeout, stops one after PER_TEST_S, so a cut-off stage names the test it was in.
# Stages:
# 1. GPU tests: tests/test_cudagraphs.py, tests/test_gpu_path.py, and a SIGKILL-resume of
#    scaleac_state.py on the GPU (bit-identical to the run left alone);
# 2. the user's command shortened (Humanoid-v5, replay ratio 64, 150 learning steps, one S&P event,
#    an evaluation every 50 steps, so its SPS is printed as it goes, a checkpoint), with the default
#    flags and with --cudagraphs; the SPS of each, and its config.json and GPU peak memory in the logs;
# 3. strict checks: tests/test_gpu_strict.py (deterministic algorithms without warn_only, two runs
#    bit for bit, pixels on cartpole-swingup among them, events between graph replays, the buffers'
#    peak memory, resume across devices);
# 4. benchmark/update_speed.py on CUDA, one row at a time: Humanoid at replay ratio 64 eager and with
#    --cudagraphs (their ratio is the clean CUDA-graph speed-up) and the pixel row (logs/rates.json:
#    sweep.py --cost --rates);
# 5. with the time left: the user's command with --no-torch-deterministic, K = 1, 2, 4 Hopper runs at
#    once on the GPU through MPS (benchmark/runs_per_gpu.py: the s of sweep.py --runs-per-gpu), then the
#    --compile rows (Hopper, Humanoid).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu_session_out}
DRY=${GPU_SESSION_DRY_RUN:-0}
BREAK=${GPU_SESSION_BREAK:-}  # a stage, 0_setup, or a pytest stage's NAME:test: it hangs, ignoring SIGTERM
LOGS=$(mktemp -d)/logs
mkdir -p "$OUT" "$LOGS"
SUMMARY="$OUT/summary.txt"
export PYTHONUNBUFFERED=1 SCALEAC_GPU_NUMBERS="$LOGS/numbers.txt"
[ "$DRY" = 1 ] || export SCALEAC_REQUIRE_RENDERING=1
START=$(date +%s)
SESSION_S=420  # the optional stage 5 runs only with what is left of this, if at least a minute
KILL_AFTER=5  # s from a step's SIGTERM to its SIGKILL
PER_TEST_S=45  # pytest-timeout's limit for one test (where it is installed)
HANG=(python3 -c "import signal, time; signal.signal(signal.SIGTERM, lambda *a: None); time.sleep(10**6)")
bundle() { tar -czf "$OUT/logs.tar.gz.tmp" -C "$(dirname "$LOGS")" logs && mv "$OUT/logs.tar.gz.tmp" "$OUT/logs.tar.gz"; }
say() { echo "$*" >> "$SUMMARY"; }
capped() {  # capped CAP_S COMMAND...: the command, SIGTERM at the cap and SIGKILL KILL_AFTER s later
    local cap=$1; shift
    timeout -k "$KILL_AFTER" "$cap" "$@"
}
why() {  # why RC: what a capped step's exit status says
    case $1 in 124) echo " (time cap: SIGTERM)" ;; 137) echo " (time cap: SIGKILL ${KILL_AFTER} s after SIGTERM)" ;; esac
}
echo "started $(date -u '+%Y-%m-%d %H:%M:%S UTC')$([ "$DRY" = 1 ] && echo ', dry run on this machine')" > "$SUMMARY"
bundle

# Setup: the carried wheels and dm_control into /tmp/site, the GL loaders into / (else /tmp/gl). It runs
# capped in a child shell, which writes the environment it sets to setup_env.sh for this one.
if [ "$DRY" != 1 ] && [ ! -f .whl/dm_control_trimmed.tar.gz ]; then
    say "setup: no .whl/ here (the carry was forgotten): run 'bash benchmark/gpu_wheels.sh' on the"
    say "  workstation, then run(command=\"bash benchmark/gpu_session.sh\", carry=[\".whl\"], timeout_s=600)"
    bundle; cat "$SUMMARY"; exit 1
fi
setup() {
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl \
        && tar -xzf .whl/dm_control_trimmed.tar.gz -C /tmp/site || { echo "SETUP FAILED: the wheels"; return 1; }
    echo "export PYTHONPATH=/tmp/site" > "$1"
    for deb in .whl/gl/*.deb; do dpkg -x "$deb" / || break; done
    if ldconfig && ldconfig -p | grep -q 'libEGL.so.1 '; then echo "GL loaders: in /"
    else
        for deb in .whl/gl/*.deb; do dpkg -x "$deb" /tmp/gl; done
        echo "export LD_LIBRARY_PATH=/tmp/gl/usr/lib/x86_64-linux-gnu\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}" >> "$1"
        echo "GL loaders: in /tmp/gl (LD_LIBRARY_PATH)"
    fi
    local nvidia_egl
    nvidia_egl=$(ls /usr/local/nvidia/share/glvnd/egl_vendor.d/*.json 2>/dev/null | head -n 1)
    if ! ls /usr/share/glvnd/egl_vendor.d/*nvidia*.json > /dev/null 2>&1 && [ -n "$nvidia_egl" ]; then
        echo "export __EGL_VENDOR_LIBRARY_FILENAMES=$nvidia_egl" >> "$1"  # where glvnd does not look
    fi
}
if [ "$DRY" != 1 ] || [ "$BREAK" = 0_setup ]; then  # the dry run uses this machine's own packages
    if [ "$BREAK" = 0_setup ]; then capped 30 "${HANG[@]}" > "$LOGS/0_setup.txt" 2>&1
    else capped 30 bash -c "$(declare -f setup); setup $LOGS/setup_env.sh" > "$LOGS/0_setup.txt" 2>&1; fi
    rc=$?
    say "0_setup: rc $rc$(why $rc)$(grep -h '^GL loaders' "$LOGS/0_setup.txt" | sed 's/^/; /')"
    if [ $rc != 0 ] || grep -q "SETUP FAILED" "$LOGS/0_setup.txt"; then
        say "  SETUP FAILED: the stages need it (0_setup.txt in logs.tar.gz)"; bundle; cat "$SUMMARY"; exit 1
    fi
    # shellcheck disable=SC1091
    [ -f "$LOGS/setup_env.sh" ] && . "$LOGS/setup_env.sh"
fi
bundle

capped 15 python3 - > "$LOGS/0_machine.txt" 2>&1 <<'EOF'
import platform, torch
cuda = torch.cuda.is_available()
print("gpu", torch.cuda.get_device_name() if cuda else "none")
print("torch", torch.__version__, "| cuda", torch.version.cuda, "| cudnn", torch.backends.cudnn.version() if cuda else None)
print("python", platform.python_version(), "|", platform.machine())
EOF
rc=$?
cat "$LOGS/0_machine.txt" >> "$SUMMARY"
[ $rc != 0 ] && say "0_machine: rc $rc$(why $rc)"

# headless rendering: EGL if it makes a context (with SCALEAC_REQUIRE_RENDERING a rendering test fails without)
if MUJOCO_GL=egl capped 15 python3 -c "import mujoco; mujoco.GLContext(64, 64).make_current()" \
    > "$LOGS/0_egl.txt" 2>&1
then export MUJOCO_GL=egl; say "MUJOCO_GL=egl: a context was made"
else export MUJOCO_GL=disable; say "MUJOCO_GL=disable: EGL made NO context ($(tail -n 1 "$LOGS/0_egl.txt"))"; fi
bundle

stage() {  # stage NAME CAP_S COMMAND...: its log in logs/NAME.txt; rc, seconds and (pytest) the counts in the summary
    local name=$1 cap=$2 begin=$(date +%s)
    shift 2
    [ "$name" = "$BREAK" ] && set -- "${HANG[@]}"  # a planted hang
    capped "$cap" "$@" > "$LOGS/$name.txt" 2>&1
    local rc=$?
    say "$name: rc $rc, $(( $(date +%s) - begin )) s of $cap s$(why $rc)$([ $rc != 0 ] && echo '  STAGE FAILED')"
    if [ -f "$LOGS/$name.xml" ]; then  # pytest's JUnit report: a skip is a failure on the GPU
        python3 - "$LOGS/$name.xml" "$DRY" >> "$SUMMARY" <<'EOF'
import sys, xml.etree.ElementTree as ET
suites = ET.parse(sys.argv[1]).getroot()
suites = [suites] if suites.tag == "testsuite" else list(suites)
count = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
passed = count["tests"] - count["failures"] - count["errors"] - count["skipped"]
verdict = "expected on CPU: CUDA only" if sys.argv[2] == "1" else "counted as failures"
print(f"  {passed} passed, {count['failures'] + count['errors']} failed, {count['skipped']} skipped"
      + (f" ({verdict})" if count["skipped"] else "")
      + ("  STAGE FAILED" if count["failures"] + count["errors"] or (count["skipped"] and sys.argv[2] != "1") else ""))
for case in (c for s in suites for c in s.iter("testcase") if c.find("failure") is not None or c.find("error") is not None):
    print(f"  failed: {case.get('classname')}::{case.get('name')}")
EOF
    elif [ $rc = 124 ] || [ $rc = 137 ]; then  # cut off: pytest -v named the test it was in
        local last
        last=$(grep -oE '^[^ ]+\.py::[^ ]+' "$LOGS/$name.txt" | tail -n 1)
        [ -n "$last" ] && say "  cut off in: $last"
    fi
    bundle
    return $rc
}
PYTEST_TIMEOUT=()
python3 -c "import pytest_timeout" 2>/dev/null && PYTEST_TIMEOUT=(--timeout "$PER_TEST_S")
say "per-test timeout: $([ ${#PYTEST_TIMEOUT[@]} -gt 0 ] && echo "$PER_TEST_S s (pytest-timeout)" || echo 'none (no pytest-timeout here)')"
pytest_stage() {  # pytest_stage NAME CAP_S TESTS...
    local name=$1 cap=$2
    shift 2
    if [ "$BREAK" = "$name:test" ]; then  # a planted hang inside a test: the summary must name it
        printf 'import signal, time\n\n\ndef test_planted_hang():\n    signal.signal(signal.SIGTERM, lambda *a: None)\n    time.sleep(10**6)\n' \
            > "$LOGS/test_planted_hang.py"
        set -- "$LOGS/test_planted_hang.py"
    fi
    stage "$name" "$cap" python3 -m pytest -v -p no:cacheprovider -rs "${PYTEST_TIMEOUT[@]}" \
        --junitxml="$LOGS/$name.xml" "$@"
}

pytest_stage 1_gpu_tests 75 tests/test_cudagraphs.py tests/test_gpu_path.py \
    "tests/test_checkpoint.py::test_sigkill_past_an_event_and_resume_is_bit_identical[scaleac_state-Hopper]"

# 2. the user's command, shortened; on the dry run Hopper at tiny sizes, on CPU, without --cudagraphs
if [ "$DRY" = 1 ]; then
    USER_CMD=(python3 scaleac_state.py --env-id Hopper-v5 --replay-ratio 4 --num-critics 3 --hidden-dim 32
              --batch-size 32 --total-timesteps 140 --learning-starts 100 --shrink-perturb-interval 120
              --eval-interval 20 --eval-episodes 1 --dormant-interval 140 --checkpoint-interval 120 --no-cuda)
    WAYS=("default")
else
    USER_CMD=(python3 scaleac_state.py --env-id Humanoid-v5 --replay-ratio 64 --total-timesteps 550
              --learning-starts 400 --shrink-perturb-interval 500 --eval-interval 50 --eval-episodes 1
              --dormant-interval 550 --checkpoint-interval 500)
    WAYS=("default" "--cudagraphs")
fi
user_command() {  # user_command WAY CAP_S: one shortened run, its last SPS line (printed at each evaluation)
    local way=$1 cap=$2 tag=${1#--} flags=()
    [ "$way" != default ] && flags=("$way")
    stage "2_user_command_$tag" "$cap" "${USER_CMD[@]}" "${flags[@]}" --no-progress-bar --log-interval 50 \
        --run-name "gpu_session_$tag" --exp-name "gpu_session_$tag"
    grep -h "SPS=" "$LOGS/2_user_command_$tag.txt" | tail -n 1 | sed "s/^/  $tag: /" >> "$SUMMARY"
    cp "runs/gpu_session_$tag/config.json" "$LOGS/2_config_$tag.json" 2>/dev/null
    capped 20 python3 - "runs/gpu_session_$tag" "$tag" >> "$SUMMARY" 2>> "$LOGS/2_peak_$tag.txt" <<'EOF'
import sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
events = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
events.Reload()
if "charts/gpu_peak_memory_gib" in events.Tags()["scalars"]:  # logged on CUDA at every --log-interval
    peak = max(e.value for e in events.Scalars("charts/gpu_peak_memory_gib"))
    print(f"  {sys.argv[2]}: GPU peak memory {peak:.2f} GiB (torch.cuda.max_memory_allocated)")
EOF
    rm -rf "runs/gpu_session_$tag"
    bundle
}
for way in "${WAYS[@]}"; do user_command "$way" 40; done

pytest_stage 3_strict 60 tests/test_gpu_strict.py
[ -f "$SCALEAC_GPU_NUMBERS" ] && sed 's/^/  /' "$SCALEAC_GPU_NUMBERS" >> "$SUMMARY"  # the peak-memory lines

# 4. one row at a time, each with its own cap (a slow row cannot take the others' numbers)
if [ "$DRY" = 1 ]; then  # one Humanoid row on CPU: the pixel rows alone would take minutes there
    SPEED=(python3 benchmark/update_speed.py --device cpu --threads 1 --windows 1 --window-updates 2 --no-compile)
    ROWS=("scaleac_state Humanoid (348, 17) T_theta=20, replay ratio 64")
else
    SPEED=(python3 benchmark/update_speed.py --device cuda --windows 2 --window-updates 200 --no-compile)
    ROWS=("scaleac_state Humanoid (348, 17) T_theta=20, replay ratio 64"
          "scaleac_state Humanoid T_theta=20, replay ratio 64, --cudagraphs"
          "scaleac_pixel N=10 (batch 256, T_theta=1)")
fi
for i in "${!ROWS[@]}"; do
    stage "4_update_speed_$i" 40 "${SPEED[@]}" --exact --only "${ROWS[$i]}" --rates-out "$LOGS/rates_$i.json"
    grep -h "^  done (" "$LOGS/4_update_speed_$i.txt" >> "$SUMMARY" || say "  (no number: ${ROWS[$i]})"
done
python3 - "$LOGS" > "$LOGS/rates.json" 2>> "$LOGS/4_rates_merge.txt" <<'EOF'
import glob, json, sys
parts = [json.load(open(path)) for path in sorted(glob.glob(f"{sys.argv[1]}/rates_*.json"))]
if parts:  # the rows of every row's run, in one rates file for sweep.py --cost --rates
    print(json.dumps({**parts[0], "about": "; ".join(p["about"] for p in parts),
                      "rows": [row for p in parts for row in p["rows"]]}, indent=1))
EOF
bundle

# 5. optional, with what is left of SESSION_S
left() { echo $(( SESSION_S - ($(date +%s) - START) )); }
if [ "$DRY" != 1 ] && [ "$(left)" -gt 60 ]; then
    user_command --no-torch-deterministic 40
fi
if [ "$DRY" = 1 ]; then  # K runs at once on one device (sweep.py --runs-per-gpu K): the s of the README
    stage 5_runs_per_gpu 60 python3 benchmark/runs_per_gpu.py --device cpu --ks 1 2 --steps 1020 --replay-ratio 1 \
        --log-interval 10 --flags="--hidden-dim 32"
elif [ "$(left)" -gt 60 ]; then
    stage 5_runs_per_gpu "$(( $(left) < 90 ? $(left) : 90 ))" python3 benchmark/runs_per_gpu.py --device cuda \
        --ks 1 2 4 --steps 1100 --log-interval 20 --mps
fi
grep -h '^{"K"' "$LOGS/5_runs_per_gpu.txt" 2>/dev/null | sed 's/^/  /' >> "$SUMMARY"
bundle
if [ "$DRY" != 1 ] && [ "$(left)" -gt 60 ]; then
    stage 5_compile "$(left)" python3 benchmark/update_speed.py --device cuda --windows 3 --window-updates 200 \
        --only compile
    grep -h "^  done (" "$LOGS/5_compile.txt" >> "$SUMMARY"
else
    say "5_compile: skipped ($(left) s left$([ "$DRY" = 1 ] && echo ', dry run'))"
fi
say "total $(( $(date +%s) - START )) s"
bundle
cat "$SUMMARY"
