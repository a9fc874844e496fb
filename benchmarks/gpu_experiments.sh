#!/usr/bin/env bash
# The paper's experiments at GPU scale, run side by side on one GPU (impure: launches processes).
#
#   bash benchmarks/gpu_experiments.sh OUT [JOB ...]     # JOBs default to all of them
#
# At a few hundred arms one closed loop leaves most of an H100 idle (it is bound by the
# per-step latency, not by FLOPs), so the experiments share the GPU as separate processes
# without preallocation. Their wall times are therefore *not* throughput figures: those come
# from benchmarks/throughput.py, run alone. Each job writes OUT/<job>/ and OUT/<job>.log and
# is stopped after $JOB_TIMEOUT seconds (default 560) so that the others' results survive.
# OL_EVAL / MOD_EVAL set the evaluation runs [s] (defaults 60 / 60, sized from measured
# wall times: online_learning with 60 s took 314 s alone on an H100; the two modification
# jobs side by side on an H200 took 204-221 s with 40 s, about 4 s of wall per second of
# evaluation, so 100 s needs more than 300 s). DAN=DIR (an
# online_learning OUT/dan folder of another run) makes the modification
# jobs use those 256 arms' DANs instead of learning their own for 300 s first, and the IK job
# the first 64 of them (at their f_thre, 200 N); IK_TARGETS sets its targets per arm (64).
# prioritized_ik_posture + prioritized_ik_gradient are prioritized_ik split in two processes
# (posture + executed feedback + the safe-posture search from IK_SEARCH starts (8) / posture +
# gradient), each within one call's time limit; _posture also runs the multi-start variant from the
# search's IK_SEARCH random starts (the DAN chooses among the same candidates the search executes).
# Compiled programs are cached in $JAX_CACHE (default /tmp/jax_cache), so a job repeated on
# the same warm machine skips most of its compile.
# The sweep is 3 c_diff x 3 lr x 2 n_thre x 2 f_thre x 2 buffer rules = 72 configs x 8 arms
# (SWEEP_EVAL [s], 60). online_learning_balanced is online_learning with the class-balanced buffer.
# LONG_CKPT=DIR resumes the long run from a carried checkpoint folder (e.g. the hour run's
# runs/long_run_hour/ckpt, unpacked from benchmarks/results/long_run_hour/ckpt.tar: same config,
# so the hour can be finished in pieces on either device; it then runs JAX physics, as the CPU
# did; LONG_IMPL overrides). Bring $OUT/long_run/ckpt back as one tar file (a call returns at
# most 8 files, 2 folders down). The examples pick their
# physics backend with --impl (default auto: MuJoCo Warp when warp-lang is installed on a GPU).
# determinism runs benchmarks/determinism.py (DET_ARMS 256 x DET_STEPS 5000) in four processes:
# two as they are, two with XLA_FLAGS=--xla_gpu_deterministic_ops=true; compare their digests.
# Run the learnability jobs alone: on an H100 (2026-12-22) learnability_online beside online_learning_prior_frozen
# left both short of their first output after 550 s, where learnability_online alone recorded in 231 s.
# learnability_{ceilings,online,peer,learners}: benchmarks/learnability.py --phases ... (LEARN_ARMS, 256); with
# LEARN_REC=FILE.npz they share one recording: run the first alone (it records and writes FILE), then the other;
# LEARN_ONLY="NAME ..." runs only those online learners (--only), to be merged into a run of record with --merge.
# online_learning_prior_frozen: the fleet prior, never updated (--fleet-prior --no-online), whose OUT/dan serves as DAN=DIR;
# prioritized_ik_prior: prioritized_ik_posture judged by the frozen l fleet prior, recorded in the same process
# (IK_AVOID="RAD ...": multistart_avoiding also at these distances, --avoid-grid; IK_BASELINES=1: the judge-free
# orders of the tries too, --rank-baselines; IK_RELEARN=1: the judge trained on each arm's executions between tries,
# --relearn; IK_POSTURE=1: judged by the posture prior instead, other arms' executed reaching postures, --posture-prior;
# IK_SAVE=1: every candidate executed and saved for benchmarks/tools/ik_rankings.py, --save-candidates);
# muscle_modification_own: the paper's method with DANs learned here (the paper's setting, whatever DAN says);
# modification_prior: approach + slew 2 judged by the frozen l + tension fleet prior (no DAN=DIR needed), recorded
# from PRIOR_ARMS (256) other arms x PRIOR_SECONDS (300): the recording's wall time follows its steps, not its arms.
# modification_tension / online_learning_tension: --dan-input length+tension [ours];
# modification_validated: --threshold validation (per-arm p_threshold from another motion) beside the paper's 0.1;
# modification_lookahead: --judge lookahead (LOOKAHEAD steps, 10), the simulation-only ceiling; MOD_SLOTS (0: every
# arm) caps the flagged arms searched per step (its metrics say how often more were flagged). The judge evaluates
# l_ref and the walk in one batched look-ahead (modify(fused=True)): on an H100 alone (2026-12-23) MOD_EVAL=10 took
# 213 s at 256 arms (1250 steps at 7.8-9.0 steps/s, 256 x 32 forks of 10 plant steps each), where the DAN-judged
# run of the same motion takes 116-134 s including the fleet prior's 71-86 s. N_RELAX=K (RELAX [mm], 2) adds K
# lengthened copies of a flagged current command to the candidates of every approach job (--n-relax K --relax MM).
# THRESHOLD=paper|validation|tuned sets modification_prior's --threshold (tuned: the p_threshold of --tune-grid that
# leaves the least danger on a third motion within 5 mm of lag, then the compared motion with it and with 0.1).
# TUNE_GRID="P ..." sets its --tune-grid (default 0.01 0.02 0.05 0.1 0.2). PRIOR_LABEL=lookahead fits its prior to
# the look-ahead's answers on the other arms' candidates instead of the safety labels (--prior-label lookahead).
# PRIOR_INPUT=length+tension+wire gives modification_prior's DAN the wire travel too (--dan-input), and
# TUNE_LEASH="L ..." [mm] tunes the leash beside the threshold (--tune-leash, with THRESHOLD=tuned): the
# modification record is THRESHOLD=tuned TUNE_GRID="0.02 0.05 0.1" TUNE_LEASH="10 20 40" PRIOR_INPUT=length+tension+wire
# N_RELAX=4 PRIOR_ARMS=1024 PRIOR_SECONDS=75 MOD_EVAL=10 (H200, 2026-12-25: 525 s).
set -u
OUT=${1:?usage: gpu_experiments.sh OUT [JOB ...]}
shift
JOBS=${*:-online_learning online_learning_balanced muscle_modification modification_approach prioritized_ik sweep calibration soak long_run determinism}
T=${JOB_TIMEOUT:-560}
DAN_ARGS=()
[ -n "${DAN:-}" ] && DAN_ARGS=(--dan "$DAN")
RELAX_ARGS=()
[ -n "${N_RELAX:-}" ] && RELAX_ARGS=(--n-relax "$N_RELAX" --relax "${RELAX:-2}")
THR_ARGS=()
[ -n "${THRESHOLD:-}" ] && THR_ARGS=(--threshold "$THRESHOLD")
[ -n "${TUNE_GRID:-}" ] && THR_ARGS+=(--tune-grid $TUNE_GRID)
[ -n "${TUNE_LEASH:-}" ] && THR_ARGS+=(--tune-leash $TUNE_LEASH)
HERE=$(cd "$(dirname "$0")/.." && pwd)
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=${JAX_CACHE:-/tmp/jax_cache}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/gpu.txt" 2>&1 || true

run() {  # name, command...
  local name=$1
  shift
  (cd "$HERE" && start=$SECONDS && timeout "$T" "$@" > "$OUT/$name.log" 2>&1
   echo "rc=$? wall=$((SECONDS - start))s" >> "$OUT/$name.log") &
}

for job in $JOBS; do
  case $job in
    online_learning) run "$job" python examples/online_learning.py --arms 256 --seconds 300 --eval-seconds "${OL_EVAL:-60}" \
                       --chunk 500 --no-progress --out "$OUT/$job" ;;
    online_learning_balanced) run "$job" python examples/online_learning.py --arms 256 --seconds 300 --eval-seconds "${OL_EVAL:-60}" \
                       --balance 1 --chunk 500 --no-progress --out "$OUT/$job" ;;
    muscle_modification) run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 ${DAN_ARGS[@]+"${DAN_ARGS[@]}"} \
                       --eval-seconds "${MOD_EVAL:-60}" --chunk 250 --no-progress --out "$OUT/$job" ;;
    modification_approach) run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 ${DAN_ARGS[@]+"${DAN_ARGS[@]}"} \
                       --eval-seconds "${MOD_EVAL:-60}" --chunk 250 --method approach --slew 2 ${RELAX_ARGS[@]+"${RELAX_ARGS[@]}"} --no-progress --out "$OUT/$job" ;;
    # [ours] the DAN on lengths and the tension before the command, learned here for 300 s (no --dan: its
    # networks have 2m inputs), and the look-ahead judge: the ceiling of the same method on the same arms
    modification_tension) run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 --dan-input length+tension \
                       --eval-seconds "${MOD_EVAL:-60}" --chunk 250 --method approach --slew 2 ${RELAX_ARGS[@]+"${RELAX_ARGS[@]}"} --no-progress --out "$OUT/$job" ;;
    # the look-ahead judge needs no DAN: without DAN=DIR nothing is learned first (--no-online)
    modification_lookahead) NO_ONLINE=(--no-online); [ -n "${DAN:-}" ] && NO_ONLINE=()
                    run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 ${DAN_ARGS[@]+"${DAN_ARGS[@]}"} ${NO_ONLINE[@]+"${NO_ONLINE[@]}"} \
                       --eval-seconds "${MOD_EVAL:-60}" --chunk 250 --method approach --slew 2 ${RELAX_ARGS[@]+"${RELAX_ARGS[@]}"} --judge lookahead \
                       --horizon "${LOOKAHEAD:-10}" --modify-slots "${MOD_SLOTS:-0}" --no-progress --out "$OUT/$job" ;;
    # [ours] each arm's p_threshold chosen on a third motion without modification; the paper's 0.1 beside it
    modification_validated) run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 ${DAN_ARGS[@]+"${DAN_ARGS[@]}"} \
                       --eval-seconds "${MOD_EVAL:-60}" --chunk 250 --method approach --slew 2 ${RELAX_ARGS[@]+"${RELAX_ARGS[@]}"} --threshold validation \
                       --no-progress --out "$OUT/$job" ;;
    # the paper's search with the loss's length unit x step cap x C_loss (modification_study --grid units):
    # 22 settings x MOD_STUDY_ARMS (32) arms in one program; needs DAN=DIR (learned DANs)
    modification_units) run "$job" python benchmarks/modification_study.py --dan "${DAN:?modification_units needs DAN=DIR}" \
                       --arms "${MOD_STUDY_ARMS:-32}" --grid units --eval-seconds "${MOD_EVAL:-60}" --max-wall $((T - 30)) \
                       --out "$OUT/$job/study.json" ;;
    # the DAN's p_threshold for approach / hold + slew (modification_study --grid thresholds): chosen on a
    # validation motion (motion seed 5), reported on the compared one; MOD_STUDY_ARMS (64) arms x 9 settings
    modification_thresholds) run "$job" bash -c "python benchmarks/modification_study.py --dan '${DAN:?modification_thresholds needs DAN=DIR}' \
                       --arms ${MOD_STUDY_ARMS:-64} --grid thresholds --eval-seconds ${MOD_EVAL:-60} --motion-seed 5 \
                       --max-wall $(((T - 30) / 2)) --out '$OUT/$job/validation.json' && \
                       python benchmarks/modification_study.py --dan '$DAN' --arms ${MOD_STUDY_ARMS:-64} --grid thresholds \
                       --eval-seconds ${MOD_EVAL:-60} --max-wall $(((T - 30) / 2)) --out '$OUT/$job/test.json'" ;;
    # [ours] the fleet prior kept frozen (the best l-only DAN at 300 s in benchmarks/learnability.py):
    # its OUT/dan is a DAN=DIR for the modification and IK jobs
    online_learning_prior_frozen) run "$job" python examples/online_learning.py --arms 256 --seconds 300 \
                       --eval-seconds "${OL_EVAL:-60}" --fleet-prior --no-online --chunk 500 --no-progress --out "$OUT/$job" ;;
    # the paper's setting whatever DAN=DIR says: the paper's method with the DANs it learns here for 300 s
    muscle_modification_own) run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 \
                       --eval-seconds "${MOD_EVAL:-60}" --chunk 250 --no-progress --out "$OUT/$job" ;;
    # [ours] modification judged by the frozen l + tension fleet prior (from 256 other arms x 300 s)
    modification_prior) run "$job" python examples/muscle_modification.py --arms 256 --seconds 300 --fleet-prior \
                       --prior-arms "${PRIOR_ARMS:-256}" --prior-seconds "${PRIOR_SECONDS:-300}" --dan-input "${PRIOR_INPUT:-length+tension}" --no-online --eval-seconds "${MOD_EVAL:-60}" --chunk 250 \
                       --method approach --slew 2 ${RELAX_ARGS[@]+"${RELAX_ARGS[@]}"} ${THR_ARGS[@]+"${THR_ARGS[@]}"} \
                       ${PRIOR_LABEL:+--prior-label $PRIOR_LABEL} --no-progress --out "$OUT/$job" ;;
    online_learning_tension) run "$job" python examples/online_learning.py --arms 256 --seconds 300 --eval-seconds "${OL_EVAL:-60}" \
                       --dan-input length+tension --chunk 500 --no-progress --out "$OUT/$job" ;;
    # prioritized_ik runs every variant in one process; _posture (with the executed-feedback
    # variant) and _gradient split it in two processes that compile side by side.
    prioritized_ik|prioritized_ik_posture|prioritized_ik_gradient)
                    IKV=(); [ "$job" = prioritized_ik_posture ] && IKV=(--no-gradient --search-starts "${IK_SEARCH:-8}" --multistart "${IK_SEARCH:-8}")
                    [ "$job" = prioritized_ik_gradient ] && IKV=(--exec-resolves 0)
                    run "$job" python examples/prioritized_ik.py --arms 64 --targets "${IK_TARGETS:-64}" --seconds 300 \
                       ${DAN_ARGS[@]+"${DAN_ARGS[@]}" --dan-arms 64 --f-thre 200} ${IKV[@]+"${IKV[@]}"} \
                       --chunk 500 --no-progress --out "$OUT/$job" ;;
    # [ours] the posture variants judged by the frozen l fleet prior (PRIOR_ARMS 1024 x PRIOR_SECONDS 75 other arms)
    prioritized_ik_prior) IK_JUDGE=(--fleet-prior --prior-arms "${PRIOR_ARMS:-1024}" --prior-seconds "${PRIOR_SECONDS:-75}")
                       [ -n "${IK_POSTURE:-}" ] && IK_JUDGE=(--posture-prior)
                       run "$job" python examples/prioritized_ik.py --arms 64 --targets "${IK_TARGETS:-64}" --f-thre 200 \
                       "${IK_JUDGE[@]}" ${IK_SAVE:+--save-candidates} --no-gradient \
                       --search-starts "${IK_SEARCH:-8}" --multistart "${IK_SEARCH:-8}" ${IK_AVOID:+--avoid-grid $IK_AVOID} \
                       ${IK_BASELINES:+--rank-baselines} ${IK_RELEARN:+--relearn} --chunk 500 --no-progress --out "$OUT/$job" ;;
    sweep) run "$job" python examples/sweep.py --arms 8 --seconds 300 --eval-seconds "${SWEEP_EVAL:-60}" --chunk 500 \
                       --c-diff 5 20 40 --lr 0.003 0.01 0.03 --n-thre 10 30 --f-thre 150 200 --balance 0 1 --no-progress --out "$OUT/$job" ;;
    calibration) run "$job" python benchmarks/sim_calibration.py --arms 256 --seconds 300 --seed 0 --max-wall $((T - 30)) --out "$OUT/$job" ;;
    soak) run "$job" python benchmarks/soak.py --arms 4096 --steps 2500 --no-progress --out "$OUT/$job" ;;
    long_run) [ -n "${LONG_CKPT:-}" ] && mkdir -p "$OUT/$job" && cp -r "$LONG_CKPT" "$OUT/$job/ckpt"
              # a carried CPU checkpoint is JAX physics: a run resumes only on its own backend
              LI=${LONG_IMPL:-auto}; [ -n "${LONG_CKPT:-}" ] && LI=${LONG_IMPL:-jax}
              run "$job" env MALLOC_ARENA_MAX="${LONG_ARENAS:-1}" python benchmarks/long_run.py --arms 64 --seconds 3600 --max-wall $((T - 15)) --impl "$LI" --malloc-trim \
                       --checkpoint-dir "$OUT/$job/ckpt" --no-progress --out "$OUT/$job" ;;
    # two processes without and two with XLA's deterministic GPU ops, side by side (each compiles its own)
    determinism) for tag in default deterministic; do
                   f=${XLA_FLAGS:-}; [ $tag = deterministic ] && f="${XLA_FLAGS:-} --xla_gpu_deterministic_ops=true"
                   for i in 1 2; do
                     run "determinism_${tag}_$i" env XLA_FLAGS="$f" JAX_COMPILATION_CACHE_DIR= python benchmarks/determinism.py \
                       --arms "${DET_ARMS:-256}" --steps "${DET_STEPS:-5000}" --chunk 500 --out "$OUT/determinism_${tag}_$i"
                   done
                 done ;;
    # the learnability run of record: one recording (256 arms x 7 x 300 s), its ceilings, its online
    # learners and the kernel peer (with LEARN_REC: one job per call, the first records); merge with --merge
    learnability_ceilings|learnability_online|learnability_peer|learnability_learners)
                    run "$job" python benchmarks/learnability.py --arms "${LEARN_ARMS:-256}" --phases "${job#learnability_}" \
                       --chunk 500 --no-progress ${LEARN_REC:+--recording "$LEARN_REC"} ${LEARN_ONLY:+--only $LEARN_ONLY} \
                       --out "$OUT/$job" ;;
    *) echo "unknown job $job" >&2 ;;
  esac
done
wait
tail -n 3 "$OUT"/*.log
