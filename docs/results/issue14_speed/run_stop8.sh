# Eighth stop (issue 14): long-term evaluation after the deferred off-road test (f70bd60),
# the simulator against SUMO, on this 2-core machine. REPO = the checkout (with .venv),
# BENCH = a scratch folder.
cd REPO
# 1. the demo's cache and checkpoints (synthetic town, 5-minute periods, ~2-5 min)
.venv/bin/lasil-pyg demo --out BENCH/demo --no-ablations
# 2. evaluation speed, SUMO vs the learned policy (eval_stop8.log)
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/demo/cache/town \
    --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --scenes 4 --rollouts 20 \
    --long-seconds 800 --long-seeds 3 --out BENCH/bench_eval_out
# 3. the simulator against SUMO at 1,000 Athens vehicles, first run (sim_stop8_first.log)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 --hidden 128 \
    --plans cv --steps 10 --sumo-seconds 300 --out BENCH/sim_athens
# 4. 1,000 / 2,000 / 5,000 Athens vehicles against SUMO, then the straight road to 20,000
#    (final_stop8.log, bench_sim_athens_stop8.json, bench_sim_straight_stop8.json)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 2000 5000 \
    --hidden 128 --plans cv --steps 10 --sumo-seconds 300 --out BENCH/sim_athens8
.venv/bin/python benchmarks/bench_sim.py --networks straight --agents 1000 2000 5000 20000 \
    --hidden 128 --plans random --steps 10 --no-sumo --out BENCH/sim_straight8
# 5. the pNEUMA reader against a plain str.split + float loop (parse_stop8.log)
.venv/bin/python benchmarks/bench_pneuma_parse.py --mb 400 --repeats 3 \
    --sample ../shared/data/pneuma_sample/sample_long.csv
# 6. training throughput at the paper size with the matmul FLOP count (training_stop8.log)
.venv/bin/python benchmarks/bench_training.py --only paper --steps 8 --rollout off \
    --threads 2 --count-flops
# 7. the metric rewrites change no score: evaluate dumps at fb7fc04 (OLD, a worktree) and at 43429f3 / 1c00752
.venv/bin/python docs/results/issue14_speed/tree_python.py OLD docs/results/issue14_speed/dump_scores.py \
    BENCH/demo/cache/town BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt BENCH/bench_eval_out old.json
.venv/bin/python docs/results/issue14_speed/dump_scores.py \
    BENCH/demo/cache/town BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt BENCH/bench_eval_out new.json
cmp old.json new.json
# 8. evaluation speed after each metric rewrite (eval_stop8b.log at ad254de, eval_stop8c.log at 43429f3,
#    eval_stop8d.log at 1c00752, eval_stop8e.log at 63dfd1b)
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/demo/cache/town \
    --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --scenes 4 --rollouts 20 \
    --long-seconds 800 --long-seeds 3 --out BENCH/bench_eval_out
