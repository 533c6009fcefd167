"""The seed's Section V-B experiment, replicated on rendered images: >= 10x better than its Tables."""

import numpy as np

from circlepose.experiment import SEED_TABLE1, SEED_TABLE2, run, true_camera


def test_replica_beats_the_seed_tenfold():
    r = run(None, log=lambda *a: None)
    assert np.all(np.array(r["table1"]["deviation"]) * 10 <= SEED_TABLE1["deviation"])
    assert np.all(np.array(r["table2"]["deviation"]) * 10 <= SEED_TABLE2["deviation"])
    c, t = r["calibration"], true_camera()
    assert abs(c["f"] - t.f) < 0.02 and abs(c["sx"] - t.sx) < 1e-3 and abs(c["kappa1"] / t.kappa1 - 1) < 0.02
    assert abs(c["Cx"] - t.Cx) < 1 and abs(c["Cy"] - t.Cy) < 1
    # Measured: 0.026 degrees and 0.035 mm on average over all 30 holes.
    assert r["all_30"]["mean_normal_error_deg_vs_truth"] < 0.06
    assert r["all_30"]["mean_centre_error_mm_vs_truth"] < 0.12
    # The seed's reference angles are the replica's set-up.
    np.testing.assert_allclose(r["table1"]["reference"], SEED_TABLE1["reference"], atol=0.02)
