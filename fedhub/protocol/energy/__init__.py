"""Energy of EC-HFRL's learning participation (paper eq. (1)) and the per-UAV energy ledger.

Energy is bookkeeping only: nothing here feeds back into rewards, sampling or aggregation.
For a UAV i in round t the ledger holds four terms, in joules:

- ``fly``   E_fly from the environment's rotary-wing model (`info["energy_fly"]`, summed per round);
- ``train`` E_train = execution time × power: by default each learner's measured compute time
  (`energy.train_model: time`, the paper's accounting); or the time estimated from FLOPs /
  effective FLOP/s, FLOPs ≈ 6 · params · samples · local_steps (forward 2 + backward 4 FLOPs per
  parameter and sample, Kaplan et al. 2020; `flops`, deterministic);
- ``comm``  E_comm: an active learner uploads its model to the cluster head and receives the
  broadcast model (`comm_energy`);
- ``agg``   E_agg at the cluster head, in two parts reported apart (`AGG_PARTS`): ``agg_ch``, the
  member link (receiving the K uploads, averaging them with 2·K·params FLOPs, broadcasting the
  result once at the farthest learner's distance: `agg_energy`), and ``agg_server``, the server
  link (sending the cluster model to the global server and receiving the global model back).

Radio models (`radio.yaml`): LEACH's first-order model (Heinzelman et al. 2002) or a rate-based
model E = P · bits / R(d) with the Shannon rate R(d) = W log2(1 + SNR(d)) over log-distance path
loss. Compute profiles (`compute.yaml`) give power and effective FLOP/s. docs/energy.md lists
every parameter with unit, default and source.

The package's modules: `profiles` (compute and radio profiles, loading them), `terms` (the
energy of training, communication and aggregation), `ledger` (`EnergyLedger`,
`LearningEnergy`, the run's `EnergyTotals`). Import every name from `fedhub.protocol.energy`.
"""

from __future__ import annotations

from fedhub.protocol.energy.ledger import (
    EnergyLedger,
    EnergyTotals,
    LearningEnergy,
)
from fedhub.protocol.energy.profiles import (
    ComputeProfile,
    EnergyProfileError,
    FirstOrderRadio,
    Profiles,
    ShannonRadio,
    available_profiles,
    load_profiles,
)
from fedhub.protocol.energy.terms import (
    AGG_PARTS,
    TERMS,
    TRAIN_FLOPS_PER_PARAM_SAMPLE,
    TRAIN_MODELS,
    agg_energy,
    agg_flops,
    comm_energy,
    model_bytes,
    rx_energy,
    train_energy,
    train_energy_measured,
    train_flops,
    tx_energy,
)

__all__ = [
    "AGG_PARTS",
    "TERMS",
    "TRAIN_MODELS",
    "TRAIN_FLOPS_PER_PARAM_SAMPLE",
    "ComputeProfile",
    "EnergyLedger",
    "EnergyTotals",
    "LearningEnergy",
    "EnergyProfileError",
    "FirstOrderRadio",
    "Profiles",
    "ShannonRadio",
    "agg_energy",
    "agg_flops",
    "available_profiles",
    "comm_energy",
    "load_profiles",
    "model_bytes",
    "rx_energy",
    "train_energy",
    "train_energy_measured",
    "train_flops",
    "tx_energy",
]

