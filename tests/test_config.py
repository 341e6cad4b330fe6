import pytest

from gvio.app.config import ConfigError, GvioConfig, load_config, save_config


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
    cfg = load_config(None, ["vio.max_features=200"])
    out = tmp_path / "config.yaml"
    save_config(cfg, out)
    again = load_config(out)
    assert again == cfg
    assert again.vio.max_features == 200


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
