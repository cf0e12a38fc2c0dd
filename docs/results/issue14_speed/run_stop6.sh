# Sixth stop (issue 14): evaluation speed and the nearest-edge cell index, on this 2-core machine.
# REPO = the checkout (with .venv), BENCH = a scratch folder.
cd REPO
# 1. the demo's cache and checkpoints (synthetic town, 5-minute periods, ~5 min)
.venv/bin/lasil-pyg demo --out BENCH/demo --no-ablations
# 2. evaluation speed, SUMO vs the learned policy (eval_stop6.log at 88a0a36, eval_stop6b.log at 436ffa2)
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/demo/cache/town \
    --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --scenes 4 --rollouts 20 \
    --long-seconds 800 --out BENCH/bench_eval_out
# 3. nearest_edge vs the lane-polygon tree alone (bench_roads_stop6.log, the nearest_edge lines)
.venv/bin/python benchmarks/bench_roads.py --sizes 10000 100000
# 4. the simulator against SUMO at 1,000 Athens vehicles (code unchanged this stop; README)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 --hidden 128 \
    --plans cv --steps 10 --sumo-seconds 300 --out BENCH/sim_athens
# 5. an interrupted evaluation resumed (checked by hand; results.json equal to an uninterrupted run's)
timeout -s INT 50 .venv/bin/lasil-pyg evaluate --bc BENCH/demo/runs/demo_bc/checkpoints/last.ckpt \
    --lasil BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --cache BENCH/demo/cache/town \
    --scenes 4 --rollouts 5 --long-seconds 300 --out BENCH/evr
.venv/bin/lasil-pyg evaluate --bc BENCH/demo/runs/demo_bc/checkpoints/last.ckpt \
    --lasil BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --cache BENCH/demo/cache/town \
    --scenes 4 --rollouts 5 --long-seconds 300 --out BENCH/evr --resume
