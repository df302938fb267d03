"""bench/whirl_kstep.py: the grey box's open-loop theta on the furuta-whirl bed's test run.

Outside fact: the plant's own whirling run (MuJoCo), which the rollouts predict from causal starts."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("whirl_kstep", ROOT / "bench" / "whirl_kstep.py")
WK = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(WK)


def test_grey_rollouts_follow_the_whirl_far_better_than_constant_velocity():
    """Fitted on the quick bed's D_sin run alone, 25 steps open loop from 10 starts of the whirl:
    RMSE^k finite at every k and at k = 25 under a quarter of the constant-velocity guess's."""
    rows = WK.kstep_table(seed=0, quick=True, kinds=(), n_starts=10, horizon=25)
    assert set(rows) == {"grey", "constant velocity"}
    assert np.isfinite(rows["grey"]).all() and rows["grey"].shape == (25,)
    assert rows["grey"][-1] < 0.25 * rows["constant velocity"][-1]
