"""ops/bench/peer_dqn.py's verdict on the return target (issue 21): a stated test, never by eye."""

from __future__ import annotations

import support


def _peer_bench():
    import importlib.util

    path = support.ROOT / "ops" / "bench" / "peer_dqn.py"
    spec = importlib.util.spec_from_file_location("peer_dqn", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_peer_benchmark_calls_the_return_target_only_when_its_interval_says_so():
    compare = _peer_bench().compare
    # Clearly above, clearly below, and too few or too spread seeds to tell.
    met = compare([400, 410, 420, 405, 415], [430, 440, 420, 435, 425])
    missed = compare([500, 500, 499, 500, 500], [200, 210, 190, 205, 195])
    unsure = compare([356.4, 500, 500], [167.3, 412.6, 411.6])
    assert met["verdict"] == "met" and met["ratio_ci95"][0] >= 0.95
    assert missed["verdict"] == "missed" and missed["ratio_ci95"][1] < 0.95
    assert missed["welch_p"] < 0.01 and missed["power_at_5pct_gap"] > 0.5
    assert unsure["verdict"] == "inconclusive" and unsure["welch_p"] > 0.05
    assert compare([500], [400])["verdict"].startswith("inconclusive")
