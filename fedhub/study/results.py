"""One finished trial's figures: the row of `results.csv` / `results.jsonl` and its curves.

`trial_rows` is the only place that reads a trial's run dir (metrics.jsonl); everything else
works from the rows it returns.
"""

from __future__ import annotations

import math
from pathlib import Path

from fedhub.protocol import names

TERMS = names.ENERGY_TERMS
#: The results table's fixed columns (the grid keys and `seed` come after `trial`).
COLUMNS = ("env", "rounds", "final_success", "best_success", "random_success",
           "heuristic_success", "reference_success", "reference_policy", "ucr_mean", "ker",
           "ktc", "ker_converged", "ktc_converged", "energy_fly_kj", "energy_train_kj",
           "energy_comm_kj", "energy_agg_kj", "energy_agg_ch_kj", "energy_agg_server_kj",
           "energy_learn_kj", "wall_s", "cpu_s")
#: The design of a trial the findings are tested on (the paper's K, b and replay kind): a column
#: of every results table whatever the grid varies, resolved from the trial's config (a finding
#: at one fixed K still needs to know that K).
DESIGN = {"protocol.K": lambda cfg: int(cfg.protocol.K),
          "protocol.b": lambda cfg: int(cfg.protocol.b),
          "replay.kind": lambda cfg: str(cfg.replay.kind)}


def design(cfg) -> dict:
    """The DESIGN columns of one trial's (typed) config."""
    return {key: get(cfg) for key, get in DESIGN.items()}


#: The reference controllers flown on the trained policy's last test episodes: the column each
#: fills. `reference` is the world's strongest hand-written controller (`envs.strongest_baseline`:
#: plume_aware on PD-Chem, lead_pursuit on SD-Fire), named in `reference_policy`.
REFERENCES = {"random": "random_success", "heuristic": "heuristic_success"}
#: KER "at the converged stage" (the paper's correlation): the mean over the diagnostics in the
#: last quarter of the run's rounds (the last diagnostic when none falls there).
CONVERGED_FRACTION = 0.75


def trial_rows(run_dir: str | Path) -> list[dict]:
    """The metrics rows of a run dir (`fedhub.journal.rundir`'s reader; a torn last line is skipped)."""
    from fedhub.journal import rundir

    return rundir.RunDir(run_dir).rows()


def _mean(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return sum(xs) / len(xs) if xs else None


def summarize(rows: list[dict], rounds_total: int, env: str) -> dict:
    """The results columns from a run's metrics rows (see COLUMNS), plus curves for the report."""
    glob = [r for r in rows if r.get("kind") == "global"]
    clus = [r for r in rows if r.get("kind") == "cluster"]
    evals = [(int(r["round"]), float(r["success_rate"])) for r in glob
             if r.get("success_rate") is not None]
    diags = [(int(r["round"]), float(r["ker"]), r.get("ktc")) for r in glob if r.get("ker") is not None]
    late = [(k, c) for t, k, c in diags if t + 1 >= CONVERGED_FRACTION * rounds_total]
    if not late and diags:
        late = [diags[-1][1:]]
    ker_conv = _mean(k for k, _ in late) if late else None
    ktc_conv = _mean(c for _, c in late) if late else None
    last = glob[-1] if glob else {}
    e = last.get("energy_total") or {}
    ucr_by_round: dict[int, list[float]] = {}
    for r in clus:
        if r.get("ucr") is not None:
            ucr_by_round.setdefault(int(r["round"]), []).append(float(r["ucr"]))
    row = {
        "env": env,
        "rounds": (int(last["round"]) + 1) if last else 0,
        "final_success": evals[-1][1] if evals else None,
        "best_success": max(s for _, s in evals) if evals else None,
        "random_success": None,  # filled by `reference_success` (same episodes as final_success)
        "heuristic_success": None,
        "reference_success": None,
        "reference_policy": None,
        "ucr_mean": _mean(r.get("ucr") for r in clus),
        "ker": _mean(k for _, k, _ in diags),
        "ktc": _mean(c for _, _, c in diags),
        "ker_converged": ker_conv,
        "ktc_converged": ktc_conv,
        **{f"energy_{k}_kj": float(e.get(k, 0.0)) / 1e3 for k in TERMS},
        # E_agg's split (cluster-head member link, server link); None in runs that predate it.
        **{f"energy_{k}_kj": (float(e[k]) / 1e3 if e.get(k) is not None else None)
           for k in ("agg_ch", "agg_server")},
    }
    row["energy_learn_kj"] = sum(row[f"energy_{k}_kj"] for k in names.LEARNING_TERMS)
    row["_final_eval_round"] = evals[-1][0] if evals else None
    curves = {"success": evals,
              "ucr": [(t, sum(v) / len(v)) for t, v in sorted(ucr_by_round.items())]}
    return row | {"_curves": curves}


def reference_success(cfg, eval_round: int | None) -> dict:
    """The reference controllers' success on exactly the episodes of the run's last test
    evaluation (round `eval_round`): the GlobalServer flies `envs.evaluate(world, policy,
    eval_episodes, eval_seed(run.seed, t), eval_uavs, **env.params)`, and the same arguments give
    the same episodes whatever the policy. Columns `random_success`, `heuristic_success`,
    `reference_success` and `reference_policy`; all None when the run never evaluated."""
    from fedhub import envs
    from fedhub.protocol import metrics

    out = dict.fromkeys((*REFERENCES.values(), "reference_success", "reference_policy"))
    if eval_round is None:
        return out
    p, env = cfg.protocol, cfg.env
    seed = metrics.eval_seed(int(cfg.run.seed), int(eval_round))

    def fly(policy: str) -> float:
        return float(envs.evaluate(env.name, policy, int(p.eval_episodes), seed, int(p.eval_uavs),
                                   world=env.world_options(), **env.params)["success_rate"])

    for policy, col in REFERENCES.items():
        if policy in envs.baseline_names(env.name):  # a third-party world has random only
            out[col] = fly(policy)
    strong = envs.strongest_baseline(env.name)
    out["reference_policy"] = strong
    out["reference_success"] = out["heuristic_success"] if strong == "heuristic" else fly(strong)
    return out
