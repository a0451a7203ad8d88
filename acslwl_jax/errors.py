"""The package's input error (a leaf module: no imports, so every layer may raise or catch it)."""

from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """An invalid configuration value; the message names the key, the value and what is allowed."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"invalid config value {key}={value!r}: {allowed}")
