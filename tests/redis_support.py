"""The test kit's redis-server for pytest: tests that need one skip when redis-server is not
installed, except in CI (``CI`` set), where .ci/run installs it and a missing one fails."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from lattice_testkit.redis import RedisMissing
from lattice_testkit.redis import RedisServer as _RedisServer


class RedisServer(_RedisServer):
    def __init__(self, folder: Path, *, appendfsync: str = "always") -> None:
        super().__init__(folder, appendfsync=appendfsync)

    def start(self) -> RedisServer:
        try:
            super().start()
        except RedisMissing as exc:
            if os.environ.get("CI"):
                raise
            pytest.skip(str(exc))
        return self
