# Ninth stop (issue 14): the step's compiled kernels and the run's light table, on this 2-core
# machine. REPO = the checkout (with .venv), BENCH = a scratch folder holding the demo
# (`lasil-pyg demo --out BENCH/demo --no-ablations`, as in run_stop8.sh step 1).
cd REPO
# 1. evaluation speed, SUMO vs the learned policy, 3 rounds in turn (eval_stop9_start.log at
#    49c7c25, one round, without --repeats / --skip-one-at-a-time; eval_stop9_ac97fc9.log one
#    round at ac97fc9; eval_stop9_repeats.log 3 rounds at a36bf6e, before the kernels;
#    eval_stop9_kernels.log at 438e9bc (scene, progress and gather kernels);
#    eval_stop9_final.log at the end; eval_stop9_final5.log the same with --repeats 5)
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/demo/cache/town \
    --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --scenes 4 --rollouts 20 \
    --long-seconds 800 --long-seeds 3 --repeats 3 --skip-one-at-a-time --out BENCH/bench_eval_out
# 2. each change alternated with its torch ops in one process (stop9/ab_*.log)
for what in lights scene progress gathers bookkeeping; do
    .venv/bin/python docs/results/issue14_speed/stop9/ab_stop9.py $what BENCH/demo/cache/town \
        BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --reps 3
done
# 3. the simulator against SUMO at 1,000 / 2,000 / 5,000 Athens vehicles, then the straight
#    road to 20,000 (sim_stop9_start.log at 49c7c25: 1,000 only; *_stop9_2833790.log and
#    sim_athens_stop9_slow.log / sim_straight_stop9_final.log at 2833790 / 78df679)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 2000 5000 \
    --hidden 128 --plans cv --steps 10 --sumo-seconds 300 --out BENCH/sim_athens9
# 3b. 1,000 Athens vehicles and SUMO in rounds, in turn (sim_athens_stop9_rounds.log with
#     --repeats 4, sim_athens_stop9_rounds2.log with --repeats 5, at 78df679)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 --hidden 128 \
    --plans cv --steps 10 --sumo-seconds 300 --repeats 4 --out BENCH/sim_athens_rounds
.venv/bin/python benchmarks/bench_sim.py --networks straight --agents 1000 2000 5000 20000 \
    --hidden 128 --plans random --steps 10 --no-sumo --out BENCH/sim_straight9
# 4. the changes alter no score: evaluate dumps at 49c7c25 (OLD, a worktree) and at the end
.venv/bin/python docs/results/issue14_speed/tree_python.py OLD docs/results/issue14_speed/dump_scores.py \
    BENCH/demo/cache/town BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt BENCH/bench_eval_out old.json
.venv/bin/python docs/results/issue14_speed/dump_scores.py \
    BENCH/demo/cache/town BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt BENCH/bench_eval_out new.json
cmp old.json new.json
