"""Run the `tandem` command of another revision beside this one (benchmarks only).

`Revision(rev)` checks the revision out into a temporary git worktree and knows how to
start its command line without installing it: revisions before the single import name
had top-level packages (`python -m sitl.cli` from the worktree); later ones are
importable as `tandem.*` through a folder of symbolic links put first on PYTHONPATH
(ahead of this checkout's editable install). `Revision(None)` is this checkout.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["Revision"]

ROOT = Path(__file__).resolve().parents[2]
_PACKAGES = ("vehicles", "comms", "analysis", "sitl")


class Revision:
    """A revision's `tandem` command: `cmd(*args)` and `env` for subprocess."""

    def __init__(self, rev: str | None) -> None:
        self.rev = rev
        self.label = "this checkout" if rev is None else f"{rev} ({_short(rev)})"
        self.env = dict(os.environ)
        self._tmp = None
        if rev is None:
            self.cwd, self.module = ROOT, "tandem.sitl.cli"
            return
        self._tmp = tempfile.TemporaryDirectory(prefix="tandem-baseline-")
        tree = Path(self._tmp.name) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(tree),
                        rev], check=True, capture_output=True)  # fmt: skip
        self.tree = tree
        self.cwd = tree
        if (tree / "sitl" / "cli" / "__main__.py").exists():
            links = Path(self._tmp.name) / "path" / "tandem"
            links.mkdir(parents=True)
            for pkg in _PACKAGES:
                (links / pkg).symlink_to(tree / pkg)
            self.env["PYTHONPATH"] = str(links.parent)
            self.module = "tandem.sitl.cli"
        else:
            self.env["PYTHONPATH"] = str(tree)
            self.module = "sitl.cli"

    def cmd(self, *args: str) -> list[str]:
        """The command line running `tandem ARGS` of this revision."""
        return [sys.executable, "-m", self.module, *args]

    def close(self) -> None:
        if self._tmp is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(self.tree)], check=False, capture_output=True)  # fmt: skip
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Revision:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _short(rev: str) -> str:
    out = subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h %s", rev],
                         capture_output=True, text=True, check=False)  # fmt: skip
    return out.stdout.strip()[:60]
