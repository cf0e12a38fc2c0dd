cd REPO
echo "HEAD $(git rev-parse --short HEAD) load $(cut -d' ' -f1-3 /proc/loadavg)"
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 2000 5000 --hidden 128 --plans cv --steps 10 --sumo-seconds 300 --out BENCH/final/sim_athens
echo "load $(cut -d' ' -f1-3 /proc/loadavg)"
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/cache_v2 --ckpt BENCH/rl_run/runs/lasil_seed0/checkpoints/last.ckpt --scenes 4 --rollouts 20 --long-seconds 800 --out BENCH/bench_eval_out
echo "load $(cut -d' ' -f1-3 /proc/loadavg)"
