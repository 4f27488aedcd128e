# PER's insertion priority in the one-round buffer (capacity = B): with `max` every stored
# transition is new and equally prioritised, so PER samples like uniform replay; `td` (each new
# transition's |δ| under the round's θ) and `mean` are the alternatives. Same short-run settings
# as quick.yaml, PD-Chem, K = 8 (measured in docs/reproduction.md).
#   fedhub sweep configs/sweeps/insert_priority.yaml --out runs/sweeps/insert_priority
name: insert_priority
base: ../pd_chem.yaml
set:
  run.rounds: 30
  topology.clusters: 2
  protocol.K: 8
  protocol.learn_starts: 512
  protocol.local_steps: 4
  protocol.eval_every: 10
  protocol.eval_episodes: 16
  protocol.diag_every: 10
  explore.eps_decay_rounds: 20
  replay.kind: per
  replay.capacity: 512
  replay.log_experience: false
grid:
  replay.insert_priority: [max, mean, td]
  protocol.b: [8, 64, 256]
seeds: [0]
