"""Regenerate `tandem_mavlink.py` from `tandem.xml` with pymavlink's mavgen.

    python -m tandem.comms.dialect.generate           # rewrite the checked-in module
    python -m tandem.comms.dialect.generate --check   # exit 1 if it is out of date

mavgen resolves `<include>common.xml</include>` relative to the including file only,
so `tandem.xml` is staged in a temporary folder next to copies of the definitions
pymavlink ships in `pymavlink/dialects/v20/` (common.xml and what it includes:
standard.xml, minimal.xml); nothing of common.xml is kept in this repository. The
result therefore depends on the installed pymavlink (its common.xml and its
generator); `PYMAVLINK_VERSION` records the version that produced the checked-in
module. mavgen's output embeds only file base names (the output's stem as
`DIALECT`, the XML files as "Generated from"), so the same inputs give the same
bytes in any folder: no normalization is applied.

Equivalent command line, run inside the staging folder:

    python -m pymavlink.tools.mavgen --lang Python3 --wire-protocol 2.0 \\
        --output tandem_mavlink.py tandem.xml
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
from importlib.metadata import version
from pathlib import Path

__all__ = [
    "DIALECT_XML",
    "MODULE",
    "MODULE_NAME",
    "PYMAVLINK_VERSION",
    "generate",
    "main",
]

HERE = Path(__file__).resolve().parent
DIALECT_XML = HERE / "tandem.xml"
MODULE_NAME = "tandem_mavlink"
MODULE = HERE / f"{MODULE_NAME}.py"
PYMAVLINK_VERSION = "2.4.50"  # the pymavlink that generated the checked-in MODULE


def _pymavlink_definitions() -> Path:
    import pymavlink

    return Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"


def _stage(folder: Path) -> Path:
    """Copy tandem.xml and, transitively, every file it includes into `folder`."""
    shipped = _pymavlink_definitions()
    shutil.copyfile(DIALECT_XML, folder / DIALECT_XML.name)
    todo, seen = [folder / DIALECT_XML.name], set()
    while todo:
        for inc in ET.parse(todo.pop()).getroot().iterfind("include"):
            name = (inc.text or "").strip()
            if name in seen:
                continue
            seen.add(name)
            src = shipped / name
            if not src.is_file():
                raise FileNotFoundError(f"{name} (included by the dialect) is not in {shipped}")
            shutil.copyfile(src, folder / name)
            todo.append(folder / name)
    return folder / DIALECT_XML.name


def generate(output_dir: Path | str, *, quiet: bool = True) -> Path:
    """Run mavgen (Python3, MAVLink 2, validation on) into `output_dir`; return the module path."""
    from pymavlink.generator import mavgen, mavparse

    out = Path(output_dir) / f"{MODULE_NAME}.py"
    with tempfile.TemporaryDirectory(prefix="tandem-mavgen-") as tmp:
        xml = _stage(Path(tmp))
        opts = mavgen.Opts(
            str(out), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True
        )
        sink = io.StringIO()
        with contextlib.redirect_stdout(sink) if quiet else contextlib.nullcontext():
            ok = mavgen.mavgen(opts, [str(xml)])
    if not ok or not out.is_file():
        raise RuntimeError(f"mavgen failed on {DIALECT_XML}:\n{sink.getvalue()}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 if out of date")
    args = ap.parse_args(argv)
    installed = version("pymavlink")
    if installed != PYMAVLINK_VERSION:
        print(
            f"note: pymavlink {installed} installed; the checked-in module was generated "
            f"with {PYMAVLINK_VERSION} (update PYMAVLINK_VERSION when regenerating)",
            file=sys.stderr,
        )
    with tempfile.TemporaryDirectory() as tmp:
        new = generate(tmp).read_bytes()
        if args.check:
            same = MODULE.is_file() and MODULE.read_bytes() == new
            print(f"{MODULE.name}: {'up to date' if same else 'OUT OF DATE'}")
            return 0 if same else 1
        MODULE.write_bytes(new)
    print(f"wrote {MODULE} ({len(new)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
