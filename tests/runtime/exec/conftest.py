"""Fixtures of the execution tests."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest


class Disks:
    """Small tmpfs disks in a test's directory, to fill for real."""

    def __init__(self, where: Path) -> None:
        self.where = where
        self.mounted: list[Path] = []

    def mount(self, size: str) -> Path:
        """A tmpfs of `size` (e.g. "64k")."""
        disk = self.where / f"disk{len(self.mounted)}"
        disk.mkdir()
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(disk)],
                       check=True, timeout=10)
        self.mounted.append(disk)
        return disk

    @staticmethod
    def fill(disk: Path) -> Path:
        """Write a file until `disk` is full (at most 4 MiB); returns the file."""
        filler = disk / "filler"
        with open(filler, "wb", buffering=0) as fh:
            for _ in range(1024):
                try:
                    fh.write(b"x" * 4096)
                except OSError:
                    break
        return filler


@pytest.fixture
def disks(tmp_path: Path) -> Iterator[Disks]:
    """Mounting needs root: without it the test is skipped. Every disk is unmounted at the
    end."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    made = Disks(tmp_path)
    try:
        yield made
    finally:
        for disk in made.mounted:
            subprocess.run(["umount", "-l", str(disk)], check=True, timeout=10)
