# Tenth stop (issue 14): the neighbour search, the policy's plan, its inputs, EGAT's attention
# and the LQR input compiled, on this 2-core machine. REPO = the checkout (with .venv), BENCH =
# a scratch folder holding the demo (`lasil-pyg demo --out BENCH/demo --no-ablations`, as in
# run_stop8.sh step 1).
cd REPO
# 1. each piece alternated with its torch ops (and the KD-tree) in one process, 1,000 Athens
#    vehicles (stop10/ab_stop10.log)
.venv/bin/python docs/results/issue14_speed/stop10/ab_stop10.py 5
# 2. the simulator against SUMO at 1,000 Athens vehicles, rounds in turn: the demo's trained
#    LASIL checkpoint with its own plans, and the random-init network with constant-velocity
#    plans as in the earlier stops (sim_athens_stop10_rounds.log)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 --hidden 128 \
    --plans cv --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --steps 10 \
    --sumo-seconds 300 --repeats 7 --out BENCH/sim_athens_rounds10
# 2b. the trained policy alone, 7 more rounds (sim_athens_stop10_rounds2.log), then 5 after the
#     LQR fix with --repeats 5 (sim_athens_stop10_rounds3.log)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 --hidden 128 \
    --plans trained --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --steps 10 \
    --sumo-seconds 300 --repeats 7 --out BENCH/sim_rounds_final
# 3. scaling: Athens to 5,000, the straight road to 20,000 (sim_scaling_stop10.log)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 2000 5000 \
    --hidden 128 --plans cv --steps 10 --no-sumo --out BENCH/sim_athens10
.venv/bin/python benchmarks/bench_sim.py --networks straight --agents 1000 2000 5000 20000 \
    --hidden 128 --plans random --steps 10 --no-sumo --out BENCH/sim_straight10
# 4. evaluation speed, SUMO vs the learned policy, 5 rounds in turn (eval_stop10_e0feb00.log
#    before the LQR input kernel, eval_stop10_final.log at the end)
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/demo/cache/town \
    --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --scenes 4 --rollouts 20 \
    --long-seconds 800 --long-seeds 3 --repeats 5 --skip-one-at-a-time --out BENCH/bench_eval_out
# 5. no score changed: the evaluate dump at 49c7c25 (OLD, a worktree, see run_stop9.sh) and now
.venv/bin/python docs/results/issue14_speed/dump_scores.py \
    BENCH/demo/cache/town BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt BENCH/bench_eval_out new.json
cmp old.json new.json
