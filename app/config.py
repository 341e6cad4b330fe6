"""The one configuration tree: the estimator sections plus the app's own (log topics, frame names).

Defaults live in the pydantic models; a YAML file overrides them, then ``--set a.b=value``
flags override that. ``save_config`` writes the effective tree next to every result.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from gvio.app.errors import UserError
from gvio.estimator.config import EstimatorConfig


class ConfigError(UserError):
    """A configuration file or override that cannot be used; the message says which."""


class TopicsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    imu: str = "/imu"
    image_compressed: str = "/camera/image/compressed"
    image_raw: str = "/camera/image_raw"
    camera_info: str = "/camera/camera_info"
    gnss: str = "/gnss/fix"
    tf_static: str = "/tf_static"
    odom: str = "/odom"
    ground_truth: str = "/ground_truth/odom"


class FramesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    body: str = "base_link"
    camera: str = "camera"
    gnss: str = "gnss"
    enu: str = "enu"


class GvioConfig(EstimatorConfig):
    """Root of the configuration tree."""

    topics: TopicsConfig = Field(default_factory=TopicsConfig)
    frames: FramesConfig = Field(default_factory=FramesConfig)


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def read_yaml_mapping(path: str | Path, what: str = "config file") -> dict:
    """The top-level mapping of a YAML file; ``ConfigError`` naming the file otherwise."""
    p = Path(path)
    try:
        loaded = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: {what} not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML: {e}") from None
    if loaded is not None and not isinstance(loaded, dict):
        raise ConfigError(f"{p}: top level must be a mapping")
    return loaded or {}


def apply_overrides(tree: dict, overrides: list[str] | None) -> dict:
    """Applies ``section.key=value`` overrides (values parsed as YAML) to ``tree`` in place."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key.sub=value")
        dotted, value = (x.strip() for x in item.split("=", 1))
        keys = dotted.split(".")
        node = tree
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {dotted}: '{k}' is not a section")
        node[keys[-1]] = _parse_scalar(value)
    return tree


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> GvioConfig:
    """Defaults, then the YAML file at ``path``, then ``key.sub=value`` overrides."""
    tree = read_yaml_mapping(path) if path is not None else {}
    apply_overrides(tree, overrides)
    try:
        return GvioConfig.model_validate(tree)
    except ValidationError as e:
        where = f"{path}" if path else "--set"
        raise ConfigError(f"{where}: invalid configuration:\n{e}") from None


def save_config(config: BaseModel, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
