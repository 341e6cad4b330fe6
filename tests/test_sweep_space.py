"""The search space: parsing, grids, and refusal of unknown keys / out-of-range values (no Ray)."""

from __future__ import annotations

import pytest

from gvio.app.config import load_config
from gvio.app.sweep.space import (
    Constraint,
    Objective,
    SpaceError,
    overrides_to_set_args,
    overrides_to_tree,
    parse_space,
    setting_id,
)


def test_grid_is_the_product_of_lists_and_ranges_with_num():
    s = parse_space(
        {
            "parameters": {
                "global_fusion.gating.chi2_confidence": [0.9, 0.99],
                "global_fusion.huber_k": {"low": 1.0, "high": 3.0, "num": 3},
                "global_fusion.gating.chi2_window": {"low": 2, "high": 8, "int": True, "num": 4},
            }
        }
    )
    g = s.grid()
    assert len(g) == 2 * 3 * 4
    assert {x["global_fusion.huber_k"] for x in g} == {1.0, 2.0, 3.0}
    assert {x["global_fusion.gating.chi2_window"] for x in g} == {2, 4, 6, 8}


@pytest.mark.parametrize(
    "key, spec, needle",
    [
        ("global_fusion.gating.chi2_confidnce", [0.9], "global_fusion.gating.chi2_confidnce: unknown"),
        ("nosuchsection.x", [1], "nosuchsection.x: unknown"),
        ("global_fusion.gating.chi2_confidence", [0.9, 1.5], "global_fusion.gating.chi2_confidence: value 1.5"),
        ("global_fusion.gating.chi2_confidence", {"low": 0.5, "high": 1.0}, "chi2_confidence: value 1.0"),
        ("global_fusion.huber_k", {"low": -1.0, "high": 2.0}, "global_fusion.huber_k: value -1.0"),
        ("global_fusion.fusion", ["adaptive", "fast"], "global_fusion.fusion: value 'fast'"),
        ("global_fusion.huber_k", {"low": 3.0, "high": 2.0}, "global_fusion.huber_k: low 3 must be below"),
        ("global_fusion.gating", [1], "global_fusion.gating: value 1"),
    ],
)
def test_bad_space_is_refused_with_the_key_named(key, spec, needle):
    with pytest.raises(SpaceError, match=None) as e:
        parse_space({"parameters": {key: spec}})
    assert needle in str(e.value)


def test_grid_refuses_a_range_without_num():
    s = parse_space({"parameters": {"global_fusion.huber_k": {"low": 1.0, "high": 2.0}}})
    with pytest.raises(SpaceError, match="global_fusion.huber_k: a range needs num"):
        s.grid()


def test_overrides_reach_the_config_as_gvio_run_set_and_as_a_yaml_tree(tmp_path):
    ov = {"global_fusion.gating.chi2_confidence": 0.99, "global_fusion.factorization": "CHOLESKY"}
    cfg = load_config(None, overrides_to_set_args(ov))
    assert cfg.global_fusion.gating.chi2_confidence == 0.99
    assert cfg.global_fusion.factorization == "CHOLESKY"
    import yaml

    p = tmp_path / "best.yaml"
    p.write_text(yaml.safe_dump(overrides_to_tree(ov)))
    cfg2 = load_config(p)
    assert cfg2.model_dump() == cfg.model_dump()


def test_setting_id_is_stable_and_order_free():
    a = setting_id({"a.b": 1, "c.d": 0.5})
    assert a == setting_id({"c.d": 0.5, "a.b": 1})
    assert a != setting_id({"a.b": 2, "c.d": 0.5})
    assert setting_id({}) == "defaults"


def test_objective_and_constraint_parsing():
    o = Objective.parse("ape_global.rmse_m:p90")
    assert (o.metric, o.agg) == ("ape_global.rmse_m", "p90")
    with pytest.raises(SpaceError, match="aggregate 'p42'"):
        Objective.parse("ape_global.rmse_m:p42")
    c = Constraint.parse("gnss_available_rate_pct:min >= 80")
    assert c.holds(85.0) and not c.holds(79.9) and not c.holds(None)
    with pytest.raises(SpaceError, match="expected metric"):
        Constraint.parse("gnss_available_rate_pct > 80")


def test_without_the_sweep_extra_the_message_names_it(monkeypatch, capsys):
    """``gvio sweep`` on an install without ray/duckdb/optuna: one line naming the extra, exit 2."""
    import builtins

    from gvio.app import cli

    real_import = builtins.__import__

    def no_duckdb(name, *a, **k):
        if name.split(".")[0] == "duckdb":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_duckdb)
    monkeypatch.delitem(__import__("sys").modules, "duckdb", raising=False)
    monkeypatch.delitem(__import__("sys").modules, "gvio.app.sweep.db", raising=False)
    assert cli.main(["sweep", "export", __file__, "/tmp"]) == 2
    err = capsys.readouterr().err
    assert "needs duckdb" in err and "gvio[sweep]" in err and "Traceback" not in err
