#!/usr/bin/env bash
# Mutation testing of the core with mutmut 3. Not part of CI; run it before trusting a refactor
# of the agents, the sampler, the replay buffer, the evaluation or the atomic writers.
#
# WHAT IT DOES
#   For each group below it copies the committed tree (`git archive $MUTATION_REV`, default HEAD: your
#   uncommitted edits and everyone else's are left out, and the working tree is never touched) into
#   $MUTATION_WORK/GROUP, writes mutmut's [mutmut] section into that copy's setup.cfg, and runs
#   `mutmut run` there. mutmut copies the package into mutants/, puts every mutant (one small change:
#   `<` for `<=`, `and` for `or`, a constant, a dropped argument, ...) behind a switch, runs the group's
#   tests once to learn which tests call each mutated function, then runs for each mutant only those
#   tests, fastest first, stopping at the first failure. So each mutant runs only tests that cover its
#   file, and of them only the ones that reach the changed function.
#
#   group     mutates                           tests it may run (edit GROUP_TESTS below when tests move)
#   atomic    vision_mscp/atomic.py             test_atomic, test_wiring, test_dataset
#   sampler   vision_mscp/data/sampler.py       test_sampler, test_mutants_sampler, test_wiring, test_value_targets,
#                                               test_replay
#   replay    vision_mscp/data/replay.py        test_replay, test_mutants_replay, test_wiring
#   evaluate  vision_mscp/training/evaluate.py  test_wiring, test_mutants_evaluate, test_ceilings, test_online (its
#                                               evaluation tests)
#   agents    vision_mscp/agents/*.py           test_losses, test_agent, test_mutants_agents, test_wiring,
#                                               test_value_targets, test_online and test_latent_online without
#                                               their end-to-end runs (they collect and pretrain a maze agent
#                                               per mutant; the unit tests reach the same functions)
#   The test_mutants_*.py files hold the tests written for a group's survivors.
#
# RUN (from the repository root)
#   .venv/bin/pip install -e '.[mutation]'     # mutmut, once (pyproject's optional extra)
#   bash scripts/mutation.sh                   # every group, one after the other
#   bash scripts/mutation.sh atomic sampler    # some groups
#   MUTATION_JOBS=2 MUTATION_REV=HEAD MUTATION_WORK=/tmp/vision-mscp-mutation MUTATION_OUT=/tmp/vision-mscp-mutation/results \
#       bash scripts/mutation.sh agents        # the defaults, spelled out
#
#   Time on 2 cores (MUTATION_JOBS=2): minutes for atomic, most of an hour for agents, whose survivors
#   each rerun every selected test that reaches the changed function (a killed mutant stops at its first
#   failing test). If an hour is the budget, run agents on its own occasion. The measured and estimated
#   times are in docs/benchmarks.md, "Mutation testing"; record a full run's times there.
#
# LAST RESULTS: every group's row and its survivors, reviewed, are in docs/benchmarks.md ("Mutation testing").
# atomic, commit 9262b86: 214 mutants, 200 killed, 14 survived, all equivalent:
#   _default_mode umask(1) for umask(0) (os.umask returns the old mask either way); "UTF-8" for "utf-8";
#   json.dumps sort_keys None or left out (False either way); is_dir(follow_symlinks=None) (falsy, as
#   False); and in _renameat2_exchange, on glibc, the libc name and use_errno mutants (9 of them:
#   CDLL(None) still finds renameat2, find_library("c") finds libc so the fallback name is unused, and
#   errno is never read). Non-equivalent mutants killed: 200 of 200.
#
# READ THE RESULTS ($MUTATION_OUT, default $MUTATION_WORK/results: outside the checkout, so nothing to commit;
# copy summary.md's rows into the docs)
#   summary.md           one row per group: mutants, killed, survived, no tests, timeout, suspicious, minutes,
#                        and the score (killed + timeout) / (killed + survived + no tests + timeout)
#   GROUP/results.txt    every mutant and its fate: killed (a test failed: good), survived (every test
#                        passed with the change: a missing test, or an equivalent mutant), no tests (no
#                        selected test reaches that function), timeout (the tests ran 15x longer than
#                        unmutated: usually an endless loop, counted as caught by mutmut but worth a look),
#                        suspicious (the run behaved oddly, e.g. a signal; rerun that mutant alone)
#   GROUP/survivors.diff the diff of every mutant that was not killed, ready to read
#   GROUP/stats.json     the counts (mutmut export-cicd-stats)
#   For each survivor either write a test that fails on its diff (then rerun the group, or just that mutant:
#   cd $MUTATION_WORK/GROUP && REPO/.venv/bin/mutmut run NAME) or record it as equivalent (the
#   same behaviour: e.g. "UTF-8" for "utf-8", a use_errno flag nothing reads) with a reason in the docs.
#   Target: at least 90% of the non-equivalent mutants killed in these modules.
#   The scratch copies stay in $MUTATION_WORK for `mutmut show NAME`, `mutmut browse` (a terminal UI) and
#   `mutmut tests-for-mutant NAME`; delete the folder when done.
#
# CAUTION: a mutant of atomic._pid_alive may send signal 1 (SIGHUP) instead of 0 to the pids its tests name
# (this process and an ended child); mutmut reports it as suspicious. Nothing else leaves the scratch copy.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MUTMUT="$ROOT/.venv/bin/mutmut"
REV="${MUTATION_REV:-HEAD}"
JOBS="${MUTATION_JOBS:-2}"
WORK="${MUTATION_WORK:-${TMPDIR:-/tmp}/vision-mscp-mutation}"
OUT="$(mkdir -p "${MUTATION_OUT:-$WORK/results}" && cd "${MUTATION_OUT:-$WORK/results}" && pwd)"
ALL_GROUPS=(atomic sampler replay evaluate agents)

declare -A GROUP_MUTATE=(
    [atomic]="vision_mscp/atomic.py"
    [sampler]="vision_mscp/data/sampler.py"
    [replay]="vision_mscp/data/replay.py"
    [evaluate]="vision_mscp/training/evaluate.py"
    [agents]="vision_mscp/agents/*"
)
ONLINE_E2E=(  # test_online's end-to-end runs: each collects and pretrains a maze agent first
    test_every_preset_runs_the_same_loop test_online_only_starts_from_fresh_networks_and_others_from_pretrained
    test_resume_mid_run_equals_the_uninterrupted_run test_sigterm_checkpoints_the_round_it_stops_at
    test_a_second_run_in_the_same_dir_needs_resume test_resume_of_a_finished_run_says_so
    test_cli_online_then_evaluate_json test_state_pointmaze_runs_with_a_tanh_gaussian_policy
    test_evaluation_protocol_with_oracle_and_random_policies
)
LATENT_E2E=(  # test_latent_online's end-to-end runs, for the same reason
    test_the_latent_loop_trains_the_policy_and_keeps_the_pretrained_networks
    test_an_interrupted_latent_run_resumes_to_the_uninterrupted_one
    test_methods_without_a_pretrained_trunk_run_the_full_update test_the_latent_mode_needs_a_pretrained_run
)
declare -A GROUP_TESTS=(
    [atomic]="tests/test_atomic.py tests/test_wiring.py tests/test_dataset.py"
    [sampler]="tests/test_sampler.py tests/test_mutants_sampler.py tests/test_wiring.py tests/test_value_targets.py
               tests/test_replay.py"
    [replay]="tests/test_replay.py tests/test_mutants_replay.py tests/test_wiring.py"
    [evaluate]="tests/test_wiring.py tests/test_mutants_evaluate.py tests/test_ceilings.py
                tests/test_online.py::test_evaluation_protocol_with_oracle_and_random_policies
                tests/test_online.py::test_random_moves_replace_five_percent_of_the_actions"
    [agents]="tests/test_losses.py tests/test_agent.py tests/test_mutants_agents.py tests/test_wiring.py
              tests/test_value_targets.py
              tests/test_online.py $(printf -- '--deselect tests/test_online.py::%s ' "${ONLINE_E2E[@]}")
              tests/test_latent_online.py $(printf -- '--deselect tests/test_latent_online.py::%s ' "${LATENT_E2E[@]}")"
)

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; }
if [[ "${1:-}" == -h || "${1:-}" == --help ]]; then usage; exit 0; fi
if [[ ! -x "$MUTMUT" ]]; then
    echo "mutation.sh: no $MUTMUT; install it with: .venv/bin/pip install -e '.[mutation]'" >&2
    exit 2
fi
groups=("$@")
[[ ${#groups[@]} -eq 0 ]] && groups=("${ALL_GROUPS[@]}")
for g in "${groups[@]}"; do
    [[ -n "${GROUP_MUTATE[$g]:-}" ]] || { echo "mutation.sh: unknown group '$g' (${ALL_GROUPS[*]})" >&2; exit 2; }
done

export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" PYTHONDONTWRITEBYTECODE=1
commit="$(git -C "$ROOT" rev-parse --short "$REV")"
[[ -f "$OUT/summary.md" ]] || {
    echo "| group | commit | mutants | killed | survived | no tests | timeout | suspicious | score | minutes |"
    echo "|---|---|---|---|---|---|---|---|---|---|"
} > "$OUT/summary.md"

for g in "${groups[@]}"; do
    dir="$WORK/$g"
    echo "=== $g: ${GROUP_MUTATE[$g]} at $commit in $dir ($JOBS jobs)"
    rm -rf "$dir" && mkdir -p "$dir"
    git -C "$ROOT" archive "$REV" | tar -x -C "$dir"
    {
        echo "[mutmut]"
        echo "source_paths = vision_mscp"
        echo "only_mutate = ${GROUP_MUTATE[$g]}"
        echo "also_copy ="
        printf '    %s\n' data_tools configs benchmarks
        echo "pytest_add_cli_args_test_selection ="
        for arg in ${GROUP_TESTS[$g]}; do printf '    %s\n' "$arg"; done
    } > "$dir/setup.cfg"
    start=$(date +%s)
    (cd "$dir" && "$MUTMUT" run --max-children "$JOBS" > "$dir/mutmut-run.log" 2>&1) || {
        echo "mutation.sh: mutmut run failed for $g; the end of $dir/mutmut-run.log:" >&2
        tail -c 3000 "$dir/mutmut-run.log" | tr '\r' '\n' | tail -n 30 >&2
        exit 1
    }
    minutes=$(( ($(date +%s) - start + 30) / 60 ))
    mkdir -p "$OUT/$g"
    (cd "$dir" && "$MUTMUT" results --all true > "$OUT/$g/results.txt" 2>&1)
    (cd "$dir" && "$MUTMUT" export-cicd-stats > /dev/null && cp mutants/mutmut-cicd-stats.json "$OUT/$g/stats.json")
    : > "$OUT/$g/survivors.diff"
    grep -Ev ': killed$' "$OUT/$g/results.txt" | sed 's/^ *//; s/:.*$//' | while read -r name; do
        [[ -n "$name" ]] && (cd "$dir" && "$MUTMUT" show "$name" >> "$OUT/$g/survivors.diff" 2>&1; echo >> "$OUT/$g/survivors.diff")
    done
    row=$("$ROOT/.venv/bin/python" - "$OUT/$g/stats.json" "$g" "$commit" "$minutes" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
caught = s["killed"] + s["timeout"]
scored = s["killed"] + s["survived"] + s["no_tests"] + s["timeout"]
score = f"{100 * caught / scored:.1f}%" if scored else "n/a"
print(f"| {sys.argv[2]} | {sys.argv[3]} | {s['total']} | {s['killed']} | {s['survived']} | {s['no_tests']} | "
      f"{s['timeout']} | {s['suspicious']} | {score} | {sys.argv[4]} |")
PY
)
    echo "$row" | tee -a "$OUT/summary.md"
done
echo "results in $OUT (summary.md, GROUP/results.txt, GROUP/survivors.diff); scratch copies in $WORK"
