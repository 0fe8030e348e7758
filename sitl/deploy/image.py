"""The tandem image (docker/Dockerfile), built where Docker Hub may be out of reach.

    python -m tandem.sitl.deploy.image base [--tag tandem-base:bookworm] [--if-missing]
    python -m tandem.sitl.deploy.image build [--tag tandem:latest] [--base IMAGE]

`base` makes a Python base image from Debian packages alone: `debootstrap
--variant=minbase bookworm` with python3, python3-venv and ca-certificates (bookworm's
Python is 3.11), imported with `docker import` (needs root and the debootstrap command;
`--if-missing` does nothing when the tag exists). `build` builds docker/Dockerfile with
`BASE_IMAGE` (default: the Dockerfile's, python:3.11-slim) and hands this machine's pip
configuration to the build as the BuildKit secret `pip`: what `pip config list` shows
(the configuration files and the PIP_* variables), with each file it names (a
certificate authority, a constraints file) carried along and renamed. Settings that name
a directory or a file:// index (a local wheel folder) cannot be seen from inside the
build and are left out, with a note. The secret is unpacked into a tmpfs for the two pip
steps only: it is in no layer of the image.

BuildKit is needed (RUN --mount): a docker client with the buildx plugin, or a client
older than 23.0 (Debian bookworm's docker.io) with DOCKER_BUILDKIT=1; `build` picks one
from PATH (and /usr/bin) and says which. Errors: one line and exit status 2.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "BASE_TAG",
    "IMAGE_TAG",
    "ImageError",
    "PipBundle",
    "build_base",
    "build_image",
    "buildkit_client",
    "image_exists",
    "main",
    "parse_pip_config",
    "pip_bundle",
]

REPO = Path(__file__).resolve().parents[2]  # a source checkout: the build context
DOCKERFILE = REPO / "docker" / "Dockerfile"
IMAGE_TAG = "tandem:latest"
BASE_TAG = "tandem-base:bookworm"
BASE_SUITE = "bookworm"  # Debian 12: python3 is 3.11
BASE_PACKAGES = ("python3", "python3-venv", "ca-certificates")
BUNDLE_DIR = "/tmp/pipconf"  # where the Dockerfile unpacks the secret (a tmpfs)
_LINE = re.compile(r"^(?P<section>[^.]+)\.(?P<key>[^=]+)=(?P<value>.*)$")


class ImageError(Exception):
    """An image could not be made (one line for the user)."""


def parse_pip_config(listing: str) -> dict[str, dict[str, str]]:
    """`pip config list` output → {section: {key: value}}; ":env:" (PIP_* variables) is
    taken as section "global", after the files (pip lets the environment win)."""
    out: dict[str, dict[str, str]] = {}
    env: dict[str, str] = {}
    for line in listing.splitlines():
        m = _LINE.match(line.strip())
        if not m:
            continue
        value = m["value"]
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        if m["section"] == ":env:":
            env[m["key"]] = value
        else:
            out.setdefault(m["section"], {})[m["key"]] = value
    if env:
        out.setdefault("global", {}).update(env)
    return out


@dataclass
class PipBundle:
    """pip.conf for inside the build, the host files it names, and what was left out."""

    conf: str
    files: dict[str, Path] = field(default_factory=dict)  # name in the bundle → host file
    dropped: list[str] = field(default_factory=list)  # "section.key token" left out

    def tar(self) -> bytes:
        """The bundle as a tar archive: pip.conf and the files, mode 0600."""
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            _add(tar, "pip.conf", self.conf.encode())
            for name, path in self.files.items():
                _add(tar, name, path.read_bytes())
        return buf.getvalue()


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mode = len(data), 0o600
    tar.addfile(info, io.BytesIO(data))


def pip_bundle(settings: dict[str, dict[str, str]]) -> PipBundle:
    """The pip configuration of `settings` as the build sees it: a token of a value that is
    an existing file becomes a file of the bundle (at BUNDLE_DIR/NAME); one that is a
    directory or a file:// URL is dropped (not visible inside the build); the rest as is."""
    bundle = PipBundle(conf="")
    names: dict[Path, str] = {}
    lines: list[str] = []
    for section, items in settings.items():
        lines.append(f"[{section}]")
        for key, value in items.items():
            kept = []
            for token in value.split():
                path = Path(token)
                if token.startswith("file:") or (path.is_absolute() and path.is_dir()):
                    bundle.dropped.append(f"{section}.{key} {token}")
                elif path.is_absolute() and path.is_file():
                    if path not in names:
                        names[path] = f"f{len(names)}-{path.name}"
                        bundle.files[names[path]] = path
                    kept.append(f"{BUNDLE_DIR}/{names[path]}")
                else:
                    kept.append(token)
            if kept:
                lines.append(f"{key} = {' '.join(kept)}")
    bundle.conf = "\n".join(lines) + "\n"
    return bundle


def host_pip_bundle() -> PipBundle:
    """This machine's pip configuration (`python -m pip config list`) as a bundle."""
    try:
        listing = subprocess.run(
            [sys.executable, "-m", "pip", "config", "list"],
            capture_output=True, text=True, check=True, timeout=60,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError) as exc:
        raise ImageError(f"cannot read the pip configuration: {exc}") from None
    return pip_bundle(parse_pip_config(listing))


def _client_version(docker: str) -> tuple[int, ...] | None:
    try:
        out = subprocess.run([docker, "--version"], check=False, capture_output=True, text=True,
                             timeout=30)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    m = re.search(r"version (\d+)\.(\d+)", out.stdout)
    return (int(m[1]), int(m[2])) if m else None


def _has_buildx(docker: str) -> bool:
    try:
        r = subprocess.run([docker, "buildx", "version"], check=False, capture_output=True,
                           timeout=30)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return False
    return r.returncode == 0


def buildkit_client() -> tuple[str, dict[str, str]]:
    """A docker client that builds with BuildKit, and the environment it needs: the first
    `docker` on PATH (then /usr/bin/docker) with buildx, or older than 23.0 (its built-in
    BuildKit, DOCKER_BUILDKIT=1)."""
    dirs = [*os.environ.get("PATH", "").split(os.pathsep), "/usr/bin"]
    seen: list[str] = []
    for d in dict.fromkeys(dirs):
        docker = shutil.which("docker", path=d) if d else None
        if docker is None or os.path.realpath(docker) in seen:
            continue
        seen.append(os.path.realpath(docker))
        if _has_buildx(docker):
            return docker, {}
        version = _client_version(docker)
        if version is not None and version < (23, 0):
            return docker, {"DOCKER_BUILDKIT": "1"}
    if not seen:
        raise ImageError("no docker command found (Debian: apt-get install docker.io)")
    raise ImageError(
        f"no docker client here builds with BuildKit ({', '.join(seen)}): "
        "install the buildx plugin, or Debian's docker.io client (/usr/bin/docker)"
    )


def image_exists(tag: str, docker: str = "docker") -> bool:
    """Whether the engine has an image `tag`."""
    try:
        r = subprocess.run([docker, "image", "inspect", tag], check=False, capture_output=True,
                           timeout=60)  # fmt: skip
    except (OSError, subprocess.SubprocessError) as exc:
        raise ImageError(f"cannot ask the Docker engine: {exc}") from None
    return r.returncode == 0


def _run(cmd: list[str], what: str, env: dict[str, str] | None = None, **kw) -> None:
    try:
        r = subprocess.run(cmd, check=False, env={**os.environ, **(env or {})}, **kw)
    except OSError as exc:
        raise ImageError(f"{what}: {exc}") from None
    if r.returncode != 0:
        raise ImageError(f"{what} failed (exit status {r.returncode}): {' '.join(cmd[:3])} ...")


def build_base(tag: str = BASE_TAG, mirror: str | None = None) -> None:
    """Make `tag` from Debian packages: debootstrap (minbase, BASE_PACKAGES), then import."""
    if shutil.which("debootstrap") is None:
        raise ImageError("the debootstrap command is missing (Debian: apt-get install debootstrap)")
    if os.geteuid() != 0:
        raise ImageError("debootstrap needs root")
    with tempfile.TemporaryDirectory(prefix="tandem-base-") as tmp:
        root = Path(tmp) / "rootfs"
        cmd = ["debootstrap", "--variant=minbase", "--include=" + ",".join(BASE_PACKAGES),
               BASE_SUITE, str(root), *([mirror] if mirror else [])]  # fmt: skip
        _run(cmd, "debootstrap", stdout=subprocess.DEVNULL)
        tar = subprocess.Popen(["tar", "-C", str(root), "-c", "."], stdout=subprocess.PIPE)
        try:
            _run(["docker", "import", "-", tag], "docker import", stdin=tar.stdout,
                 stdout=subprocess.DEVNULL)  # fmt: skip
        finally:
            tar.stdout.close()  # type: ignore[union-attr]
            tar.wait()


def build_image(tag: str = IMAGE_TAG, base: str | None = None, quiet: bool = False) -> None:
    """Build docker/Dockerfile as `tag` (BASE_IMAGE `base` if given), with this machine's
    pip configuration as the BuildKit secret `pip`."""
    docker, env = buildkit_client()
    bundle = host_pip_bundle()
    print(f"building {tag} with {docker}{' (DOCKER_BUILDKIT=1)' if env else ''}"
          + (f" on {base}" if base else ""), file=sys.stderr)  # fmt: skip
    for what in bundle.dropped:
        print(f"  pip setting left out of the build (not visible inside it): {what}",
              file=sys.stderr)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="tandem-pip-") as tmp:
        secret = Path(tmp) / "pip.tar"
        fd = os.open(secret, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(bundle.tar())
        cmd = [docker, "build", "-f", str(DOCKERFILE), "-t", tag,
               "--secret", f"id=pip,src={secret}",
               *(["--build-arg", f"BASE_IMAGE={base}"] if base else []),
               *(["--quiet"] if quiet else []), str(REPO)]  # fmt: skip
        _run(cmd, f"docker build of {tag}", env=env)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tandem.sitl.deploy.image",
                                     description=__doc__.split("\n\n")[0])  # fmt: skip
    sub = parser.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("base", help="a Python base image from Debian packages (debootstrap)")
    b.add_argument("--tag", default=BASE_TAG)
    b.add_argument("--mirror", help="Debian mirror URL (debootstrap's default otherwise)")
    b.add_argument("--if-missing", action="store_true", help="nothing to do if the tag exists")
    i = sub.add_parser("build", help="the tandem image (docker/Dockerfile)")
    i.add_argument("--tag", default=IMAGE_TAG)
    i.add_argument("--base", metavar="IMAGE", help="BASE_IMAGE (default: python:3.11-slim)")
    i.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    try:
        if args.cmd == "base":
            if args.if_missing and image_exists(args.tag):
                print(f"{args.tag}: already there", file=sys.stderr)
                return 0
            build_base(args.tag, args.mirror)
            print(f"{args.tag}: made from Debian {BASE_SUITE}", file=sys.stderr)
        else:
            build_image(args.tag, args.base, args.quiet)
    except ImageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
