"""The cloud pipeline's judgements over the history: drift against the estimates' uncertainty,
and the gains an axis has now (its model's capture gains followed through applied changes)."""

from __future__ import annotations

from machdr.cloud.config import default
from machdr.cloud.pipeline import Pipeline, current_gains
from machdr.cloud.store import Store


def model(bm, bm_err, k_mt=1e6, k_err=1e3):
    return {"params": {"jm": 0.05, "bm": bm}, "stderr": {"jm": 1e-5, "bm": bm_err},
            "groups": {"k_mt": k_mt, "ct_mt": 200.0, "k_mt_stderr": k_err, "ct_mt_stderr": 1.0}}


def pipe(tmp_path):
    return Pipeline(default(), Store(tmp_path / "h.db"), tmp_path)


def test_noise_within_the_uncertainty_is_not_drift(tmp_path):
    d = pipe(tmp_path).drift(model(5.0, 0.6), model(4.6, 0.6))   # -8 % at ±12 % each
    assert not d["flag"] and d["changes"]["bm"] < -0.05


def test_a_stiffness_loss_beyond_its_uncertainty_is_drift(tmp_path):
    d = pipe(tmp_path).drift(model(5.0, 0.6), model(5.0, 0.6, k_mt=0.8e6))
    assert d["flag"] and "k_mt down 20.0 %" in d["message"]


def test_a_small_but_certain_change_below_the_threshold_is_not_drift(tmp_path):
    d = pipe(tmp_path).drift(model(5.0, 0.001), model(5.0, 0.001, k_mt=0.97e6))
    assert not d["flag"]   # 3 % < drift_threshold (5 %), however sure


G0 = {"kpp": 30.0, "kvp": 40.0, "kvi": 3000.0}
G1 = {"kpp": 37.0, "kvp": 79.0, "kvi": 1500.0}
G2 = {"kpp": 27.0, "kvp": 79.0, "kvi": 1500.0}


def change(action, before, after):
    return {"action": action, "before": before, "after": after}


def test_current_gains_follow_the_applied_changes_in_order():
    chain = [change("capture", None, None), change("applied", G0, G1), change("applied", G1, G2)]
    assert current_gains(G0, chain) == G2          # model captured at G0, two applies since
    assert current_gains(G1, chain) == G2
    assert current_gains(G2, chain) == G2          # captured after both: stays


def test_a_rollback_returns_to_the_restored_set_and_refusals_change_nothing():
    chain = [change("applied", G0, G1), change("refused", G1, G2), change("rolled_back", G1, G0)]
    assert current_gains(G0, chain) == G0
    assert current_gains(None, chain) is None
