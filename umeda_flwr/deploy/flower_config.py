"""SuperLink connections in the Flower configuration file (``$FLWR_HOME/config.toml``).

flwr 1.42 reads ``[superlink.<name>]`` tables from ``config.toml`` in ``FLWR_HOME``
(default ``~/.flwr``): ``address`` (``host:port`` of the SuperLink's HTTP API),
``root-certificates`` (absolute path of the CA that signed the SuperLink's certificate)
and ``insecure`` (plain HTTP). ``flwr run . <name>`` and ``flwr supernode ... <name>`` use
them. A missing file is created with Flower's own default content first, so the
``local`` simulation connection keeps working.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import tomli_w

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

CONFIG_FILE = "config.toml"


def flwr_home() -> Path:
    """The Flower home as flwr resolves it: ``$FLWR_HOME`` or ``~/.flwr``."""
    home = os.environ.get("FLWR_HOME")
    return Path(home) if home else Path.home() / ".flwr"


def config_path(home: Path) -> Path:
    """``<home>/config.toml``."""
    return Path(home) / CONFIG_FILE


def read(home: Path) -> dict[str, Any]:
    """The parsed configuration (Flower's default if the file does not exist yet)."""
    path = config_path(home)
    if not path.exists():
        from flwr.cli.constant import DEFAULT_FLOWER_CONFIG_TOML

        return tomllib.loads(DEFAULT_FLOWER_CONFIG_TOML)
    return tomllib.loads(path.read_text())


def write_connection(
    home: Path, name: str, *, address: str, root_certificates: str | None = None
) -> Path:
    """Add or replace ``[superlink.<name>]``: TLS with ``root_certificates``, else insecure."""
    if root_certificates is not None and not Path(root_certificates).is_absolute():
        raise ValueError(f"root_certificates must be an absolute path, got {root_certificates}")
    config = read(home)
    superlink = config.setdefault("superlink", {})
    entry: dict[str, Any] = {"address": address}
    if root_certificates is None:
        entry["insecure"] = True
    else:
        entry["root-certificates"] = root_certificates
    superlink[name] = entry
    return _write(home, config)


def remove_connection(home: Path, name: str) -> bool:
    """Remove ``[superlink.<name>]``; False if it was not there."""
    if not config_path(home).exists():
        return False
    config = read(home)
    superlink = config.get("superlink", {})
    if name not in superlink or not isinstance(superlink[name], dict):
        return False
    del superlink[name]
    if superlink.get("default") == name:
        del superlink["default"]
    _write(home, config)
    return True


def _write(home: Path, config: dict[str, Any]) -> Path:
    path = config_path(home)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".toml.tmp")
    tmp.write_text(tomli_w.dumps(config))
    tmp.replace(path)
    return path
