# scale_10k: 10,048 UAVs on one 2-core machine: 157 clusters × 64 UAVs, K = 64, and one pool of
# 2 Learner processes shared by all clusters (topology.learner_pool) instead of one Learner per
# cluster: 157 × (Explorer + ClusterHead) + 2 Learners + the GlobalServer = 317 actor processes.
# Per cluster and round as scale_1024 (16 UAVs fly for B = 512 new transitions, 64 batched local
# updates). Measured, a few rounds end to end, in docs/scale.md / docs/benchmarks.md with
#   nice -n 10 .venv/bin/python ops/bench/scale.py --uavs 10048 --rounds 2
# (about 90 CPU-s per round: run it only on a machine with ~14 GiB free).
run:
  seed: 0
  rounds: 4
  checkpoint_every: 10
env:
  name: pd_chem
  params:
    failure_penalty: 50.0
topology:
  clusters: 157
  uavs_per_cluster: 64
  explorer_uavs: 16
  explorer_procs: 1
  envs_per_explorer: 4
  learner_procs: 1
  learner_pool: 2
protocol:
  budget: 512               # B per cluster per round
  K: 64                     # every UAV of the cluster learns each round
  b: 64
  local_steps: 16
  target_sync: 10
  learn_starts: 512         # learning from round 0
  eval_every: 10
  eval_episodes: 16
  eval_uavs: 8
  diag_every: 10
  diag_samples: 4096
replay:
  kind: per
  capacity: 10000           # 20 rounds of B; 157 clusters × 10k transitions
dqn:
  hidden: [128, 128]
explore:
  eps_start: 1.0
  eps_end: 0.2
  eps_decay_rounds: 100
runtime:
  mode: process
  torch_threads: 1
  call_timeout_s: 3600        # a cluster head waits behind up to 156 clusters queued on the 2-Learner pool
  allocator: system           # memory-bound: with `reuse` every process holds its peak (at 1,024 UAVs
                              # 2.38 MB PSS a UAV against 1.97, docs/benchmarks.md "The allocator")
