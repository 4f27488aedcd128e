# PD-Chem (position-dependent chemical leak): the studied setting of the paper (§V-A).
#
# 4 clusters of 64 UAVs. Per cluster and round, 16 UAVs fly (one Explorer process with 4 env
# instances of 4 UAVs) and deliver exactly B = 512 new transitions; K = 16 of the 64 UAVs are
# active learners, each drawing its own minibatch of b = 64 from the cluster's PER buffer
# (K and b from the paper's grid, K ∈ {8, 16, 32, 64}, b ∈ {8, ..., 256}). B does not depend
# on K: more learners reuse the same experience, they never buy more of it.
# The K logical learners of a cluster are served by one Learner process (batched update).
# The paper's studied setting (`make up` runs configs/quickstart.yaml, smaller); a full run
# takes minutes on a 2-core machine.
#   fedhub up configs/pd_chem.yaml [--set protocol.K=32 --set protocol.b=128]
# Hyper-parameters tuned in issue 7 (docs/results.md, "Tuning"): 300 rounds, 3 seeds, final test
# success 83.6 ± 0.5 % vs the straight-line heuristic's 74.0 % on the same episodes, random 0 %;
# ~2.3 min in process mode on 2 cores.
run:
  seed: 0
  rounds: 300
  checkpoint_every: 25
env:
  name: pd_chem
  params:                   # the env's defaults (docs/envs.md) except:
    failure_penalty: 50.0   # a lost UAV costs more than a mission earns (~44); with 10 the learner
                            # never leaves the hazard-blind straight line (docs/results.md)
topology:
  clusters: 4
  uavs_per_cluster: 64
  explorer_uavs: 16
  explorer_procs: 1
  envs_per_explorer: 4
  learner_procs: 1
protocol:
  budget: 512               # B per cluster per round
  K: 16                     # active learners per cluster per round
  b: 64                     # minibatch size per learner
  local_steps: 16           # fresh Adam per round: 1 step ≈ lr·sign(g) learns nothing in 300 rounds
  target_sync: 10           # rounds between target-network syncs (160 local steps per target)
  learn_starts: 1024        # two rounds of experience before the first update
  eval_every: 10            # E
  eval_episodes: 64         # x eval_uavs = 512 UAV-episodes per evaluation
  eval_uavs: 8
  diag_every: 25            # D: KER/KTC diagnostics
  diag_samples: 4096        # R·b pooled draws for T_p
  high_td_p: 0.05
  ker_estimator: per_minibatch   # the paper's KER estimator
  stage: refinement         # PD-Chem's key experiences are corrective (paper §V-A): one κ rule for the whole run
  stage_threshold: 0.3
  leach_p: 0.1              # LEACH: every UAV is CH once per 10-round epoch on average
replay:
  kind: per
  capacity: 50000
  alpha: 0.6
  beta0: 0.4
  beta_final: 1.0
dqn:
  hidden: [128, 128]
  lr: 0.001
  gamma: 0.99               # detours over the plume must be worth their delay
  optimizer: adam
  grad_clip: 10.0
explore:
  eps_start: 1.0
  eps_end: 0.2              # keeps producing off-line data the refinement learns from
  eps_decay_rounds: 100
energy:
  profiles: default         # packaged compute + radio profiles (fedhub/profiles/)
  member_to_ch_m: 100.0
  ch_to_server_m: 500.0
runtime:
  mode: process
  torch_threads: 1
