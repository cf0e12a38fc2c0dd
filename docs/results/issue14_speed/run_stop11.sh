# Eleventh stop (issue 14): EGATConv's training matmul shapes, the one kernel accessor; the
# measurements repeated at the final code on this 2-core machine. REPO = the checkout (with
# .venv), BENCH = a scratch folder holding the demo (`lasil-pyg demo --out BENCH/demo
# --no-ablations`, as in run_stop8.sh step 1).
cd REPO
# 1. the paper-size training step, 9c74ee6's EGATConv training path alternated with the
#    working tree's in one run (stop11/ab_train.log)
.venv/bin/python docs/results/issue14_speed/stop11/ab_train.py 9c74ee6 32
# 2. training throughput and its matmul floor (training_stop11.log; the same command at the
#    start of the stop, 9c74ee6: training_stop11_start.log)
.venv/bin/python benchmarks/bench_training.py --only paper --steps 8 --rollout off --threads 2 \
    --count-flops
# 3. the simulator against SUMO at 1,000 Athens vehicles, the demo's trained LASIL policy,
#    rounds in turn (sim_athens_stop11_rounds.log)
.venv/bin/python benchmarks/bench_sim.py --networks athens --agents 1000 --hidden 128 \
    --plans trained --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --steps 10 \
    --sumo-seconds 300 --repeats 5 --out BENCH/sim_rounds11
# 4. evaluation speed, SUMO vs the learned policy, rounds in turn (eval_stop11.log)
.venv/bin/python benchmarks/bench_eval.py --cache BENCH/demo/cache/town \
    --ckpt BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt --scenes 4 --rollouts 20 \
    --long-seconds 800 --long-seeds 3 --repeats 3 --skip-one-at-a-time --out BENCH/bench_eval_out
# 5. no score changed (old.json: the evaluate dump at 49c7c25, see run_stop10.sh)
.venv/bin/python docs/results/issue14_speed/dump_scores.py \
    BENCH/demo/cache/town BENCH/demo/runs/demo_lasil/checkpoints/last.ckpt BENCH/bench_eval_out new.json
cmp old.json new.json
# 6. a bfloat16 matmul on this CPU (AVX2, no native bf16) against float32, same shapes, same
#    run (stop11/bf16_matmul.log; why LASILModule warns about bf16 precisions here)
.venv/bin/python -c "
import torch,time
torch.set_num_threads(2)
for dt in (torch.float32, torch.bfloat16, torch.float32):
    a=torch.randn(4260,512).to(dt); b=torch.randn(512,512).to(dt)
    for _ in range(3): a@b
    n = 20 if dt==torch.float32 else 3
    t=time.perf_counter()
    for _ in range(n): a@b
    dtm=(time.perf_counter()-t)/n
    print(dt, f'{dtm*1e3:.2f} ms', f'{2*4260*512*512/dtm/1e9:.1f} GFLOP/s')
print(torch.backends.cpu.get_cpu_capability(), torch.ops.mkldnn._is_mkldnn_bf16_supported())
"
# 7. the raw pNEUMA reader against the plain loop (parse_stop11.log)
.venv/bin/python benchmarks/bench_pneuma_parse.py --mb 400 --repeats 3 \
    --sample ../shared/data/pneuma_sample/sample_long.csv
# 8. prepare's CPU per track and its projection to 500k tracks (prepare_stop11.log), then the
#    eighth stop's code (3840974, in a worktree WT with its extensions built) alternated with
#    this stop's on the same data (stop11/ab_prepare.log)
.venv/bin/lasil-pyg synth --preset bench --out BENCH/bench_raw --quiet
.venv/bin/python benchmarks/bench_prepare.py BENCH/bench_raw --workers 1 --lights-from-net
git worktree add WT 3840974 && (cd WT && ../REPO/.venv/bin/python setup.py -q build_ext --inplace)
.venv/bin/python docs/results/issue14_speed/stop11/ab_prepare.py BENCH/bench_raw 3 3840974=WT HEAD=.
