# scale_1024: 1,024 UAVs on one 2-core machine: 16 clusters × 64 UAVs, K = 64 (every UAV of a
# cluster is an active learner each round). Per cluster and round, 16 UAVs fly (one Explorer
# process, 4 env instances of 4 UAVs) for exactly B = 512 new transitions, and one Learner
# process computes the 64 local updates batched. 16 × (Explorer + Learner + ClusterHead) + the
# GlobalServer = 49 actor processes. Measured in docs/benchmarks.md / docs/scale.md with
#   .venv/bin/python ops/bench/scale.py --quick
# and trained end to end, monitor live, with
#   fedhub up configs/scale_1024.yaml
run:
  seed: 0
  rounds: 20
  checkpoint_every: 10
env:
  name: pd_chem
  params:
    failure_penalty: 50.0
topology:
  clusters: 16
  uavs_per_cluster: 64
  explorer_uavs: 16
  explorer_procs: 1
  envs_per_explorer: 4
  learner_procs: 1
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
  capacity: 20000           # 16 clusters × 20k transitions stay small in memory
dqn:
  hidden: [128, 128]
explore:
  eps_start: 1.0
  eps_end: 0.2
  eps_decay_rounds: 100
runtime:
  mode: process
  torch_threads: 1
  call_timeout_s: 300
