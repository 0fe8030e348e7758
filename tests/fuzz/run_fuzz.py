"""Fuzz every decoder that takes bytes from outside (the targets of `targets.py`).

    python tests/fuzz/run_fuzz.py [--target NAME ...] [--inputs N] [--seconds S]
                                  [--engine atheris|mutate] [--seed K] [--out DIR]

Default: every target, 100 000 inputs each, coverage-guided by atheris (libFuzzer) in one
child process per target, run one after the other (one fuzzing process at a time). Each
target starts from its seed corpus (real frames from pack_states, real datagrams, the
built-in scenarios, real MCAP logs). `--engine mutate` is this file's own seeded mutation
loop (bit flips, interesting integers, inserts, deletions, splices), not coverage-guided:
what tests/test_fuzz.py runs, and the fallback where atheris is missing.

Per input: a time limit (SIGALRM, `--limit-s`, 5 s: a hang is a finding), and the child
runs under an address-space limit (RLIMIT_AS 6 GiB: an allocation a length field asks for
fails there instead of swapping). Any exception other than the target's documented
rejection, and any failed property (`targets.Finding`), is a finding: counted by kind,
the first input of each kind saved under OUT/findings/TARGET/ and printed as hex.

Printed per target: inputs run, the code's own rejection counters, findings, peak memory
(the process' peak RSS; tracemalloc's peak per input while replaying the corpus), and the
coverage reached: libFuzzer's edge and feature counts (atheris) and the line and branch
coverage of the target's modules, measured by replaying the final corpus under coverage.py.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import re
import resource
import signal
import subprocess
import sys
import tempfile
import time
import traceback
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # `import targets` (tests/fuzz is not a package)

DEFAULT_INPUTS = 100_000
LIMIT_S = 5.0  # per input
AS_LIMIT_BYTES = 6 << 30


class Hang(BaseException):
    """An input ran past the time limit."""


def _alarm(signum, frame):
    raise Hang("input ran longer than the per-input limit")


@dataclass
class Findings:
    """Findings of one target by kind: count, first input, its traceback."""

    kinds: dict[str, dict] = field(default_factory=dict)
    save_to: Path | None = None

    def add(self, name: str, data: bytes, exc: BaseException) -> str:
        tb = traceback.extract_tb(exc.__traceback__)
        where = next((f"{Path(fr.filename).name}:{fr.lineno}" for fr in reversed(tb)
                      if "tandem" in fr.filename or "/work/" in fr.filename), "?")  # fmt: skip
        msg = str(exc).splitlines()[0][:120] if str(exc) else ""
        key = f"{type(exc).__name__} at {where}" + (f": {msg}" if "Finding" in
                                                    type(exc).__name__ else "")  # fmt: skip
        k = self.kinds.get(key)
        if k is None:
            k = self.kinds[key] = {"count": 0, "input_hex": data[:512].hex(), "len": len(data),
                                   "message": msg, "traceback": "".join(
                                       traceback.format_exception(exc))[-3000:]}  # fmt: skip
            if self.save_to is not None:
                d = self.save_to / name
                d.mkdir(parents=True, exist_ok=True)
                path = d / (hashlib.sha1(key.encode()).hexdigest()[:12] + ".bin")
                path.write_bytes(data)
                k["file"] = str(path)
        k["count"] += 1
        return key


def run_input(fn, data: bytes, findings: Findings, name: str, limit_s: float = LIMIT_S):
    """fn(data) with the time limit; any exception escaping is a finding."""
    signal.setitimer(signal.ITIMER_REAL, limit_s)
    try:
        fn(data)
    except (Exception, Hang) as exc:  # MemoryError and RecursionError are Exceptions
        signal.setitimer(signal.ITIMER_REAL, 0)
        return findings.add(name, data, exc)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    return None


# ---------------------------------------------------------------------- mutation loop

_INTERESTING = (b"\x00", b"\xff", b"\xfd", b"\x7f", b"\x80", b"\x01", b"\xfe",
                b"\xff\xff", b"\x00\x00", b"\xff\xff\xff\xff", (1 << 60).to_bytes(8, "little"),
                (2**63 - 1).to_bytes(8, "little"), b"\xff" * 8, b"\x00" * 8,
                b"nan", b"inf", b"1e999", b"[[[[", b'"', b"\n[", b"=")  # fmt: skip


def mutate(rng: random.Random, data: bytes, corpus: list[bytes], max_len: int) -> bytes:
    """One to four random edits of `data` (seeded; reproducible)."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(8)
        n = len(b)
        if op == 0 and n:  # flip a bit
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # a random byte
            b[rng.randrange(n)] = rng.randrange(256)
        elif op == 2:  # overwrite with an interesting value
            v = rng.choice(_INTERESTING)
            i = rng.randrange(n + 1)
            b[i : i + len(v)] = v
        elif op == 3:  # insert random bytes
            i = rng.randrange(n + 1)
            b[i:i] = rng.randbytes(rng.choice((1, 2, 4, 8, 32)))
        elif op == 4 and n:  # delete a range
            i = rng.randrange(n)
            del b[i : i + rng.choice((1, 2, 4, 16, 256))]
        elif op == 5 and n:  # duplicate a range
            i = rng.randrange(n)
            j = min(n, i + rng.choice((1, 4, 16, 64)))
            b[i:i] = b[i:j]
        elif op == 6 and corpus:  # splice with another input
            other = rng.choice(corpus)
            i, j = rng.randrange(n + 1), rng.randrange(len(other) + 1)
            b = b[:i] + other[j:]
        elif op == 7 and n:  # truncate
            del b[rng.randrange(n) :]
    return bytes(b[:max_len])


def mutation_run(name: str, inputs: int, seed: int = 0, limit_s: float = LIMIT_S,
                 seconds: float | None = None, save_to: Path | None = None) -> dict:  # fmt: skip
    """Run target `name` on its seeds, then on mutants of them, `inputs` in all."""
    import targets

    t = targets.TARGETS[name]
    rng = random.Random(seed)
    corpus = [s[: t.max_len] for s in t.seeds()]
    findings = Findings(save_to=save_to)
    old = signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    n = 0
    try:
        for s in corpus[:inputs]:
            run_input(t.fn, s, findings, name, limit_s)
            n += 1
        while n < inputs and (seconds is None or time.perf_counter() - t0 < seconds):
            data = mutate(rng, rng.choice(corpus), corpus, t.max_len)
            run_input(t.fn, data, findings, name, limit_s)
            n += 1
    finally:
        signal.signal(signal.SIGALRM, old)
    return {"target": name, "engine": "mutate", "inputs": n, "wall_s": time.perf_counter() - t0,
            "rejections": t.counters(), "findings": findings.kinds,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # fmt: skip


# ---------------------------------------------------------------------- atheris child


def _child(name: str, inputs: int, seconds: float | None, work: Path, limit_s: float) -> None:
    """One target under atheris; writes work/stats.json as it goes (libFuzzer exits)."""
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT_BYTES, AS_LIMIT_BYTES))
    import atheris

    with atheris.instrument_imports(include=["tandem"]):
        import targets

    t = targets.TARGETS[name]
    findings = Findings(save_to=work / "findings")
    state = {"n": 0, "t0": time.perf_counter()}

    def dump() -> None:
        stats = {
            "target": name,
            "engine": "atheris",
            "inputs": state["n"],
            "wall_s": time.perf_counter() - state["t0"],
            "rejections": t.counters(),
            "findings": findings.kinds,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
        tmp = work / "stats.json.tmp"
        tmp.write_text(json.dumps(stats, default=str))
        tmp.replace(work / "stats.json")

    def one(data: bytes) -> None:
        state["n"] += 1
        run_input(t.fn, data, findings, name, limit_s)
        if state["n"] % 5000 == 0 or state["n"] >= inputs:
            dump()

    signal.signal(signal.SIGALRM, _alarm)
    args = [sys.argv[0], f"-runs={inputs}", "-seed=1", f"-max_len={t.max_len}", "-timeout=0",
            "-rss_limit_mb=0", "-print_final_stats=1", "-reload=0",
            str(work / "corpus"), str(work / "seeds")]  # fmt: skip
    if seconds:
        args.insert(1, f"-max_total_time={int(seconds)}")
    atheris.Setup(args, one)
    dump()
    atheris.Fuzz()


def atheris_run(name: str, inputs: int, seconds: float | None, out: Path,
                limit_s: float) -> dict:  # fmt: skip
    import targets

    work = out / name
    (work / "corpus").mkdir(parents=True, exist_ok=True)
    (work / "seeds").mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(targets.TARGETS[name].seeds()):
        (work / "seeds" / f"seed-{i:03d}").write_bytes(s)
    (work / "stats.json").unlink(missing_ok=True)
    cmd = [sys.executable, __file__, "--child", name, "--inputs", str(inputs),
           "--out", str(out), "--limit-s", str(limit_s)]  # fmt: skip
    if seconds:
        cmd += ["--seconds", str(seconds)]
    with open(work / "libfuzzer.log", "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False)
    text = (work / "libfuzzer.log").read_text(errors="replace")
    stats = json.loads((work / "stats.json").read_text()) if (work / "stats.json").exists() \
        else {"target": name, "inputs": 0, "findings": {}, "rejections": {}}  # fmt: skip
    stats["exit_status"] = proc.returncode
    cov = re.findall(r"#(\d+)\s+\w+\s+cov: (\d+) ft: (\d+) corp: (\d+)/(\S+)", text)
    if cov:
        _, edges, ft, corp, size = cov[-1]
        stats.update(edges=int(edges), features=int(ft), corpus=int(corp), corpus_size=size)
    m = re.search(r"stat::number_of_executed_units: (\d+)", text)
    if m:
        stats["libfuzzer_units"] = int(m.group(1))
    m = re.search(r"stat::peak_rss_mb:\s+(\d+)", text)
    if m:
        stats["peak_rss_mb"] = max(stats.get("peak_rss_mb", 0), int(m.group(1)))
    if proc.returncode not in (0,) and not stats.get("findings"):
        stats["findings"] = {
            f"child exited {proc.returncode}": {"count": 1, "message": text[-2000:]}
        }
    return stats


# ---------------------------------------------------------------------- coverage replay


def coverage_replay(name: str, inputs: list[bytes], limit_s: float = LIMIT_S) -> dict:
    """Line and branch coverage of the target's files over `inputs`, and the largest
    tracemalloc peak of one input."""
    import coverage
    import targets

    t = targets.TARGETS[name]
    cov = coverage.Coverage(data_file=None, branch=True, include=list(t.files))
    findings = Findings()
    old = signal.signal(signal.SIGALRM, _alarm)
    peak = 0
    cov.start()
    try:
        for data in inputs:
            tracemalloc.start()
            run_input(t.fn, data, findings, name, limit_s)
            peak = max(peak, tracemalloc.get_traced_memory()[1])
            tracemalloc.stop()
    finally:
        cov.stop()
        signal.signal(signal.SIGALRM, old)
    out = {"replayed": len(inputs), "tracemalloc_peak_mb": peak / 2**20, "files": {}}
    stmts = run = br = br_run = 0
    for f in t.files:
        a = cov._analyze(f)
        nums = a.numbers
        stmts += nums.n_statements
        run += nums.n_executed
        br += nums.n_branches
        br_run += nums.n_branches - nums.n_missing_branches
        out["files"][Path(f).name] = (f"{nums.n_executed}/{nums.n_statements} lines, "
                                      f"{nums.n_branches - nums.n_missing_branches}/"
                                      f"{nums.n_branches} branches")  # fmt: skip
    out["lines"] = f"{run}/{stmts} ({100 * run / max(1, stmts):.1f} %)"
    out["branches"] = f"{br_run}/{br} ({100 * br_run / max(1, br):.1f} %)"
    return out


# ---------------------------------------------------------------------- report


def _print(stats: dict) -> None:
    print(f"== {stats['target']} ({stats.get('engine', '?')}): {stats['inputs']} inputs "
          f"in {stats.get('wall_s', 0):.1f} s")  # fmt: skip
    rej = stats.get("rejections", {})
    print("   counters:   " + ", ".join(f"{k} {v}" for k, v in rej.items() if v) or "-")
    f = stats.get("findings", {})
    print(f"   findings:   {sum(v['count'] for v in f.values())} in {len(f)} kinds")
    for key, v in f.items():
        where = " " + v["file"] if "file" in v else ""
        print(f"     - {key} x{v['count']}; first input ({v.get('len', '?')} B): "
              f"{v.get('input_hex', '')[:160]}{where}")  # fmt: skip
    mem = f"peak RSS {stats.get('peak_rss_mb', 0):.0f} MB"
    if "tracemalloc_peak_mb" in stats:
        mem += f", tracemalloc peak per input {stats['tracemalloc_peak_mb']:.2f} MB"
    print(f"   memory:     {mem}")
    cov = []
    if "edges" in stats:
        cov.append(f"libFuzzer edges {stats['edges']}, features {stats['features']}, "
                   f"corpus {stats['corpus']} ({stats['corpus_size']})")  # fmt: skip
    if "lines" in stats:
        cov.append(f"lines {stats['lines']}, branches {stats['branches']} over "
                   f"{stats['replayed']} corpus inputs")  # fmt: skip
    print("   coverage:   " + ("; ".join(cov) or "-"))
    for fname, c in stats.get("files", {}).items():
        print(f"     {fname}: {c}")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--target", action="append", help="a target name (repeatable; default all)")
    p.add_argument("--inputs", type=int, default=DEFAULT_INPUTS, help="inputs per target")
    p.add_argument("--seconds", type=float, help="stop a target after this many seconds")
    p.add_argument("--engine", choices=("atheris", "mutate"), default=None)
    p.add_argument("--seed", type=int, default=0, help="the mutation loop's seed")
    p.add_argument("--limit-s", type=float, default=LIMIT_S, help="per-input time limit")
    p.add_argument("--out", type=Path, help="work folder (corpora, findings, logs)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="tandem-fuzz-"))
    if a.child:
        _child(a.child, a.inputs, a.seconds, out / a.child, a.limit_s)
        return 0
    engine = a.engine
    if engine is None:
        try:
            import atheris  # noqa: F401
        except ImportError as exc:
            print(f"atheris unavailable ({exc}); using the mutation loop", file=sys.stderr)
            engine = "mutate"
        else:
            engine = "atheris"
    import targets

    names = a.target or list(targets.TARGETS)
    unknown = [n for n in names if n not in targets.TARGETS]
    if unknown:
        p.error(f"unknown target(s) {', '.join(unknown)}; known: {', '.join(targets.TARGETS)}")
    print(f"engine {engine}, {a.inputs} inputs per target, work folder {out}")
    everything, bad = [], 0
    for name in names:
        t = targets.TARGETS[name]
        if engine == "atheris":
            stats = atheris_run(name, a.inputs, a.seconds, out, a.limit_s)
            corpus = sorted((out / name / "corpus").iterdir()) + sorted(
                (out / name / "seeds").iterdir()
            )
            replay = [f.read_bytes() for f in corpus]
        else:
            stats = mutation_run(name, a.inputs, a.seed, a.limit_s, a.seconds,
                                 save_to=out / "findings")  # fmt: skip
            replay = [s[: t.max_len] for s in t.seeds()]
            rng = random.Random(a.seed)
            replay += [mutate(rng, rng.choice(replay), replay, t.max_len) for _ in range(2000)]
        stats.update(coverage_replay(name, replay, a.limit_s))
        _print(stats)
        everything.append(stats)
        bad += sum(v["count"] for v in stats.get("findings", {}).values())
    targets.close_all()
    if a.json:
        a.json.write_text(json.dumps(everything, indent=1, default=str))
    print(f"total: {sum(s['inputs'] for s in everything)} inputs, {bad} findings")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
