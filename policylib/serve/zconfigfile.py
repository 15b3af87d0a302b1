"""Zenoh config files read bounded: the file and every certificate and key file it names.

:func:`policylib.serve.zconfig.build_config` loads a ``--zenoh-config`` file with
:func:`read_config_text` (the one bounded reader, :func:`policylib.trust.keys.read_bounded`;
YAML files turned into JSON through PyYAML), parses it with ``zenoh.Config.from_json5``,
and checks each TLS file it names with :func:`check_tls_files` before zenoh opens it. So a
FIFO or a device there is a :class:`~policylib.errors.ConfigError`, never a hang or an
endless read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from policylib.errors import ConfigError
from policylib.serve.linkwatch import config_value
from policylib.trust.keys import read_bounded

__all__ = ["MAX_CONFIG_BYTES", "MAX_PEM_BYTES", "TLS_FILE_KEYS", "check_tls_files", "read_config_text"]

#: Largest zenoh config file read (a generated one is about 2 KiB).
MAX_CONFIG_BYTES = 1 << 20
#: Largest certificate or private key file a config may name.
MAX_PEM_BYTES = 1 << 20
#: The TLS keys of a zenoh config that name certificate and private key files.
TLS_FILE_KEYS = (
    "root_ca_certificate",
    "listen_certificate",
    "listen_private_key",
    "connect_certificate",
    "connect_private_key",
)


def read_config_text(path: str | Path) -> str:
    """The JSON5 text of a zenoh config file (a ``.yaml``/``.yml`` file as JSON), read bounded.

    :raises ConfigError: the file is missing, not a regular file, too large, not UTF-8, or bad YAML.
    """
    data = read_bounded(path, MAX_CONFIG_BYTES, "zenoh config file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"cannot read the zenoh config {path}: {e}") from None
    if Path(path).suffix.lower() not in (".yaml", ".yml"):
        return text
    import yaml

    try:
        return json.dumps(yaml.safe_load(text))
    except yaml.YAMLError as e:
        raise ConfigError(f"cannot read the zenoh config {path}: not YAML: {e}") from None


def check_tls_files(config: Any, path: str | Path) -> None:
    """Read every certificate and private key file that ``config`` (loaded from ``path``) names, bounded.

    :raises ConfigError: one is missing, not a regular file or too large.
    """
    for key in TLS_FILE_KEYS:
        named = config_value(config, f"transport/link/tls/{key}")
        if isinstance(named, str) and named:
            read_bounded(named, MAX_PEM_BYTES, f"{key} file (named by {path})")
