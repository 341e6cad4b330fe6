import logging

import pytest

from gvio.app.config import ConfigError, GvioConfig, load_config, save_config
from gvio.estimator.config import _VIO_FLAT_KEYS, VioConfig


def test_defaults_and_yaml_and_set_override(tmp_path):
    cfg = load_config()
    assert cfg.global_fusion.gating.chi2_confidence == 0.95
    p = tmp_path / "c.yaml"
    p.write_text("global_fusion:\n  gating:\n    sigma_rms_threshold_m: 3.5\ntopics:\n  imu: /imu/data\n")
    cfg = load_config(p, ["global_fusion.gating.chi2_confidence=0.99", "global_fusion.fusion=always"])
    assert cfg.global_fusion.gating.sigma_rms_threshold_m == 3.5
    assert cfg.global_fusion.gating.chi2_confidence == 0.99
    assert cfg.global_fusion.fusion == "always"
    assert cfg.topics.imu == "/imu/data"


def test_effective_config_round_trips(tmp_path):
    cfg = load_config(None, ["vio.frontend.max_features=200"])
    out = tmp_path / "config.yaml"
    save_config(cfg, out)
    again = load_config(out)
    assert again == cfg
    assert again.vio.frontend.max_features == 200


def test_legacy_flat_vio_keys_are_moved_with_a_warning(tmp_path, caplog):
    """The VIO section's old flat keys (before it was split into sections) still work, from a
    YAML file and from --set, each with a warning naming the new path."""
    p = tmp_path / "old.yaml"
    p.write_text("vio:\n  max_features: 200\n  fail_max_speed_mps: 40.0\n  window:\n    keyframes: 8\n")
    with caplog.at_level(logging.WARNING, logger="gvio.estimator.config"):
        cfg = load_config(p, ["vio.init_min_span_s=2.5", "vio.preint_integration_variance=1e-7"])
    assert cfg.vio.frontend.max_features == 200
    assert cfg.vio.failure.max_speed_mps == 40.0
    assert cfg.vio.initialisation.min_span_s == 2.5
    assert cfg.vio.imu.integration_variance == 1e-7
    assert cfg.vio.window.keyframes == 8  # nested keys beside flat ones are kept
    warned = " ".join(r.getMessage() for r in caplog.records)
    for old, new in [
        ("max_features", "frontend.max_features"),
        ("fail_max_speed_mps", "failure.max_speed_mps"),
        ("init_min_span_s", "initialisation.min_span_s"),
        ("preint_integration_variance", "imu.integration_variance"),
    ]:
        assert f"vio.{old} is deprecated; use vio.{new}" in warned
    # The same values given the new way: the same tree, and no warning.
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gvio.estimator.config"):
        new = load_config(
            None,
            [
                "vio.frontend.max_features=200",
                "vio.failure.max_speed_mps=40.0",
                "vio.window.keyframes=8",
                "vio.initialisation.min_span_s=2.5",
                "vio.imu.integration_variance=1e-7",
            ],
        )
    assert new == cfg and not caplog.records
    # Every old key lands on an existing field (the sections forbid unknown keys).
    defaults = VioConfig()
    for old, (section, key) in _VIO_FLAT_KEYS.items():
        value = getattr(getattr(defaults, section), key)
        assert getattr(getattr(VioConfig.model_validate({old: value}), section), key) == value


def test_legacy_flat_vio_key_given_twice_is_a_clear_error():
    with pytest.raises(ConfigError) as e:
        load_config(None, ["vio.max_features=200", "vio.frontend.max_features=100"])
    assert "vio.frontend.max_features" in str(e.value)


@pytest.mark.parametrize(
    "text, overrides, needle",
    [
        ("global_fusion:\n  gating:\n    chi2_confidence: 1.5\n", [], "chi2_confidence"),
        ("nonsense_key: 1\n", [], "nonsense_key"),
        ("- a\n- b\n", [], "mapping"),
        ("a: [unclosed\n", [], "YAML"),
        ("", ["global_fusion.huber_k"], "key.sub=value"),
    ],
)
def test_bad_config_is_a_clear_error(tmp_path, text, overrides, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p, overrides)
    assert needle in str(e.value)


def test_missing_file():
    with pytest.raises(ConfigError, match="not found"):
        load_config("/nonexistent/cfg.yaml")


def test_root_type():
    assert isinstance(load_config(), GvioConfig)


def test_yes_no_settings_read_from_yaml():
    """YAML reads a bare yes / no as a boolean: the yes/no/auto settings take it as meant."""
    from gvio.app.config import load_config

    assert load_config(None, ["global_fusion.odom_gravity_aligned=no"]).global_fusion.odom_gravity_aligned == "no"
    assert load_config(None, ["global_fusion.odom_gravity_aligned=yes"]).global_fusion.odom_gravity_aligned == "yes"
    assert load_config(None, []).global_fusion.odom_gravity_aligned == "auto"
