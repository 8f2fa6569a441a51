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
#
# Each stage has a hard cap: `timeout` sends SIGTERM, and SIGKILL 15 s later (the training loops only
# note a SIGTERM, so a process stuck in a CUDA call would hold the command to the tool's limit). The
# caps of stages 1-4 add up to 405 s, and stage 5 gets what is left of 480 s; with the setup (at most
# 45 s) and every stage hanging to its SIGKILL the command still ends within 9 minutes (540 s).
# A skipped test in a GPU stage counts as a failure (SCALEAC_REQUIRE_RENDERING=1 too).
# Stages:
# 1. GPU tests: tests/test_cudagraphs.py, tests/test_gpu_path.py, and a SIGKILL-resume of
#    scaleac_state.py on the GPU (bit-identical to the run left alone);
# 2. the user's command shortened (Humanoid-v5, replay ratio 64, 150 learning steps, one S&P event,
#    one evaluation and dormant measurement, a checkpoint) three ways: the default flags,
#    --cudagraphs, --no-torch-deterministic; the SPS of each in the summary;
# 3. strict checks: tests/test_gpu_strict.py (deterministic algorithms without warn_only, two runs
#    bit for bit, pixels on cartpole-swingup among them, events between graph replays, the buffers'
#    peak memory, resume across devices);
# 4. benchmark/update_speed.py on CUDA, the Humanoid and pixel rows (also as logs/rates.json: sweep.py --cost --rates);
# 5. --compile rows, only with the time left.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu_session_out}
DRY=${GPU_SESSION_DRY_RUN:-0}
BREAK=${GPU_SESSION_BREAK:-}
LOGS=$(mktemp -d)/logs
mkdir -p "$OUT" "$LOGS"
SUMMARY="$OUT/summary.txt"
: > "$SUMMARY"
export PYTHONUNBUFFERED=1 SCALEAC_GPU_NUMBERS="$LOGS/numbers.txt"
[ "$DRY" = 1 ] || export SCALEAC_REQUIRE_RENDERING=1
START=$(date +%s)
SESSION_S=480  # stage 5 (--compile) runs with what is left of this, if at least a minute
KILL_AFTER=15  # s from a stage's SIGTERM to its SIGKILL
bundle() { tar -czf "$OUT/logs.tar.gz.tmp" -C "$(dirname "$LOGS")" logs && mv "$OUT/logs.tar.gz.tmp" "$OUT/logs.tar.gz"; }
say() { echo "$*" >> "$SUMMARY"; }

# Setup: the carried wheels and dm_control into /tmp/site, the GL loaders into / (else /tmp/gl)
if [ -d .whl ] && [ "$DRY" != 1 ]; then  # the dry run uses this machine's own packages
    if python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl \
        > "$LOGS/0_setup.txt" 2>&1 && tar -xzf .whl/dm_control_trimmed.tar.gz -C /tmp/site >> "$LOGS/0_setup.txt" 2>&1
    then export PYTHONPATH=/tmp/site; else say "setup: the wheels did not install (0_setup.txt)"; bundle; exit 1; fi
    for deb in .whl/gl/*.deb; do dpkg -x "$deb" / >> "$LOGS/0_setup.txt" 2>&1 || break; done
    if ldconfig >> "$LOGS/0_setup.txt" 2>&1 && ldconfig -p | grep -q 'libEGL.so.1 '; then say "GL loaders: in /"
    else
        for deb in .whl/gl/*.deb; do dpkg -x "$deb" /tmp/gl; done
        export LD_LIBRARY_PATH="/tmp/gl/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
        say "GL loaders: in /tmp/gl (LD_LIBRARY_PATH)"
    fi
    NVIDIA_EGL=$(ls /usr/local/nvidia/share/glvnd/egl_vendor.d/*.json 2>/dev/null | head -n 1)
    if ! ls /usr/share/glvnd/egl_vendor.d/*nvidia*.json > /dev/null 2>&1 && [ -n "$NVIDIA_EGL" ]; then
        export __EGL_VENDOR_LIBRARY_FILENAMES="$NVIDIA_EGL"  # the driver's vendor file, where glvnd does not look
    fi
fi

python3 - > "$LOGS/0_machine.txt" 2>&1 <<'EOF'
import platform, torch
cuda = torch.cuda.is_available()
print("gpu", torch.cuda.get_device_name() if cuda else "none")
print("torch", torch.__version__, "| cuda", torch.version.cuda, "| cudnn", torch.backends.cudnn.version() if cuda else None)
print("python", platform.python_version(), "|", platform.machine())
EOF
cat "$LOGS/0_machine.txt" >> "$SUMMARY"

# headless rendering: EGL if it makes a context (with SCALEAC_REQUIRE_RENDERING a rendering test fails without)
if MUJOCO_GL=egl timeout -k 5 30 python3 -c "import mujoco; mujoco.GLContext(64, 64).make_current()" \
    > "$LOGS/0_egl.txt" 2>&1
then export MUJOCO_GL=egl; say "MUJOCO_GL=egl: a context was made"
else export MUJOCO_GL=disable; say "MUJOCO_GL=disable: EGL made NO context ($(tail -n 1 "$LOGS/0_egl.txt"))"; fi
bundle

stage() {  # stage NAME CAP_S COMMAND...: its log in logs/NAME.txt; rc, seconds and (pytest) the counts in the summary
    local name=$1 cap=$2 begin=$(date +%s)
    shift 2
    [ "$name" = "$BREAK" ] && set -- python3 -c \
        "import signal, time; signal.signal(signal.SIGTERM, lambda *a: None); time.sleep(10**6)"  # a planted hang
    timeout -k "$KILL_AFTER" "$cap" "$@" > "$LOGS/$name.txt" 2>&1
    local rc=$? why=""
    [ $rc = 124 ] && why=" (time cap: SIGTERM)"
    [ $rc = 137 ] && why=" (time cap: SIGKILL ${KILL_AFTER} s after SIGTERM)"
    say "$name: rc $rc, $(( $(date +%s) - begin )) s of $cap s$why$([ $rc != 0 ] && echo '  STAGE FAILED')"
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
EOF
    fi
    bundle
    return $rc
}
pytest_stage() {  # pytest_stage NAME CAP_S TESTS...
    local name=$1 cap=$2
    shift 2
    stage "$name" "$cap" python3 -m pytest -q -p no:cacheprovider -rs --junitxml="$LOGS/$name.xml" "$@"
}

pytest_stage 1_gpu_tests 90 tests/test_cudagraphs.py tests/test_gpu_path.py \
    "tests/test_checkpoint.py::test_sigkill_past_an_event_and_resume_is_bit_identical[scaleac_state-Hopper]"

# 2. the user's command, shortened; on the dry run Hopper at tiny sizes, on CPU, without --cudagraphs
if [ "$DRY" = 1 ]; then
    USER_CMD=(python3 scaleac_state.py --env-id Hopper-v5 --replay-ratio 4 --num-critics 3 --hidden-dim 32
              --batch-size 32 --total-timesteps 140 --learning-starts 100 --shrink-perturb-interval 120
              --eval-interval 140 --eval-episodes 1 --dormant-interval 140 --checkpoint-interval 120 --no-cuda)
    WAYS=("default" "--no-torch-deterministic")
else
    USER_CMD=(python3 scaleac_state.py --env-id Humanoid-v5 --replay-ratio 64 --total-timesteps 550
              --learning-starts 400 --shrink-perturb-interval 500 --eval-interval 550 --eval-episodes 1
              --dormant-interval 550 --checkpoint-interval 500)
    WAYS=("default" "--cudagraphs" "--no-torch-deterministic")
fi
for way in "${WAYS[@]}"; do
    flags=(); [ "$way" != default ] && flags=("$way")
    tag=${way#--}
    stage "2_user_command_$tag" 60 "${USER_CMD[@]}" "${flags[@]}" --no-progress-bar --log-interval 100 \
        --run-name "gpu_session_$tag" --exp-name "gpu_session_$tag"
    grep -h "SPS=" "$LOGS/2_user_command_$tag.txt" | tail -n 1 | sed "s/^/  $tag: /" >> "$SUMMARY"
    rm -rf "runs/gpu_session_$tag"
done

pytest_stage 3_strict 60 tests/test_gpu_strict.py
[ -f "$SCALEAC_GPU_NUMBERS" ] && sed 's/^/  /' "$SCALEAC_GPU_NUMBERS" >> "$SUMMARY"  # the peak-memory lines

if [ "$DRY" = 1 ]; then  # one Humanoid row on CPU: the pixel rows alone would take minutes there
    SPEED=(python3 benchmark/update_speed.py --device cpu --threads 1 --windows 1 --window-updates 2 --no-compile
           --only "replay ratio 64")
else
    SPEED=(python3 benchmark/update_speed.py --device cuda --windows 3 --window-updates 200 --no-compile
           --only "Humanoid (348, 17) T_theta=20" "Humanoid T_theta=20" "scaleac_pixel N=10 (batch")
fi
stage 4_update_speed 75 "${SPEED[@]}" --rates-out "$LOGS/rates.json"  # for sweep.py --cost --rates (in logs.tar.gz)
grep -h "^  done (" "$LOGS/4_update_speed.txt" >> "$SUMMARY"  # each row as it ended (a capped stage keeps them)

LEFT=$(( SESSION_S - ($(date +%s) - START) ))
if [ "$DRY" != 1 ] && [ "$LEFT" -gt 60 ]; then
    stage 5_compile "$LEFT" python3 benchmark/update_speed.py --device cuda --windows 3 --window-updates 200 \
        --only compile
    grep -h "^  done (" "$LOGS/5_compile.txt" >> "$SUMMARY"
else
    say "5_compile: skipped ($LEFT s left$([ "$DRY" = 1 ] && echo ', dry run'))"
fi
say "total $(( $(date +%s) - START )) s"
bundle
cat "$SUMMARY"
