# Fifth stop (issue 14): simulator before/after and against SUMO, on this 2-core machine.
# REPO = the checkout (with .venv), OLD = a worktree of 4d9870f (the stop's start),
# tree_python.py runs a script against OLD's lasil_pyg instead of the editable install
# (it drops the editable finder from sys.meta_path and checks lasil_pyg.__file__).
cd REPO
# 1. A/B, alternated, three runs each (ab_stop5.log)
for i in 1 2 3; do
  .venv/bin/python tree_python.py OLD OLD/benchmarks/bench_sim.py --networks athens \
      --agents 1000 5000 --hidden 128 --plans cv --steps 10 --no-sumo
  .venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 5000 \
      --hidden 128 --plans cv --steps 10 --no-sumo
done
# 2. the new code against SUMO in one run, then the straight road to 20,000 (final_stop5.log)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 2000 5000 \
    --hidden 128 --plans cv --steps 10 --sumo-seconds 300 --out OUT/sim_athens
.venv/bin/python benchmarks/bench_sim.py --networks straight --agents 1000 2000 5000 20000 \
    --hidden 128 --plans random --steps 10 --no-sumo --out OUT/sim_straight
