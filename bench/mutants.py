"""A small mutation check of the tests the grid's completeness rests on (`make mutants`).

Each mutant is one exact edit of one source file that breaks a guarantee the tests claim to
check. For each: the snippet must occur exactly once; it is replaced in place, the mutant's fast
tests run (``pytest -x``), and the file is ALWAYS restored (try/finally, also on Ctrl-C or
SIGTERM). A mutant is *killed* when a test fails, *survived* when they all pass (a missing
test: write it, do not drop the mutant), *broken* when pytest could not run them at all
(collection or build errors: the mutant tests nothing, fix it). Exit status 1 unless every
mutant was killed.

The run refuses to start when a target file has uncommitted changes (``git diff --quiet``):
restoring must give back exactly the committed text, and nobody's work in progress is touched.

Kernel binaries: pyopencl's disk cache records every ``#include`` of a program with its
checksum (pyopencl.cache.get_dependencies), so a mutated kernels/*.cl is rebuilt even when the
program source only includes it; the test run below observed that (the bounds mutant is killed
through ``#include "im_entry.cl"``). The pytest runs still get a private, temporary
XDG_CACHE_HOME (pyopencl's and PoCL's caches live under it) so that no mutated binary lands in
the user's cache; ``--shared-cache`` reuses the user's cache instead (faster, same verdicts).

Adding a mutant: append a :class:`Mutant` to :data:`MUTANTS` (file relative to the repository
root, the exact original snippet, its replacement, the fast tests that should kill it).

    .venv/bin/python bench/mutants.py              # all mutants
    .venv/bin/python bench/mutants.py --list
    .venv/bin/python bench/mutants.py --only classify-crossing-closed dropped-brick
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BOUNDS_TESTS = ("tests/kernels/test_bounds.py",)


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # relative to the repository root
    original: str  # exact snippet; must occur exactly once in the file
    replacement: str
    tests: tuple[str, ...]  # pytest paths or node ids: fast (not slow) tests that should kill it
    why: str = ""


MUTANTS: list[Mutant] = [
    Mutant(
        name="negative-strength-no-swap",
        file="kernels/im_grid.cl",
        original="hi += s * (pos ? kn : kf);\n        lo += s * (pos ? kf : kn);",
        replacement="hi += s * kn;\n        lo += s * kf;",
        tests=BOUNDS_TESTS,
        why="im_box_bounds: a negative strength must take its far point for hi, near for lo",
    ),
    Mutant(
        name="dda-exit-off-by-one",
        file="kernels/im_dda.cl",
        original="return all(s->cell >= lo) && all(s->cell <= hi);",
        replacement="return all(s->cell >= lo) && all(s->cell < hi);",
        tests=("tests/kernels/test_dda.py",),
        why="im_dda_step: the DDA ends one cell early on the upper faces",
    ),
    Mutant(
        name="dropped-brick",
        file="server/render/grid.py",
        original="table[ids[stored]] = np.nonzero(stored)[0].astype(np.int32)",
        replacement="table[ids[stored][:-1]] = np.nonzero(stored)[0][:-1].astype(np.int32)",
        tests=(
            "tests/render/test_engine.py::test_front_keeps_every_brick_the_dense_grid_finds_alive",
        ),
        why="Preparation._corners: the last alive brick never reaches the brick table",
    ),
    Mutant(
        name="classify-crossing-closed",
        file="kernels/im_grid.cl",
        original="if (fhi < threshold - slack) return 0;",
        replacement="if (flo < threshold - slack) return 0;",
        tests=BOUNDS_TESTS,
        why="im_classify: a box the surface crosses (lo < T < hi) is closed",
    ),
    Mutant(
        name="classify-slack-sign-closed",
        file="kernels/im_grid.cl",
        original="if (fhi < threshold - slack) return 0;",
        replacement="if (fhi < threshold + slack) return 0;",
        tests=BOUNDS_TESTS,
        why="im_classify: the slack narrows the 'may cross' verdict: a peak just above T closed",
    ),
    Mutant(
        name="classify-slack-sign-interior",
        file="kernels/im_grid.cl",
        original="if (flo > threshold + slack) return 1;",
        replacement="if (flo > threshold - slack) return 1;",
        tests=BOUNDS_TESTS,
        why="im_classify: a box whose minimum is just below T is called interior",
    ),
    Mutant(
        name="tighten-drops-last-layer",
        file="server/render/grid.py",
        original="hi = np.minimum((hot.max(axis=0) + 1) * lat.brick_size, prep.box_hi)",
        replacement="hi = np.minimum(hot.max(axis=0) * lat.brick_size, prep.box_hi)",
        tests=(
            "tests/kernels/test_bounds.py::test_tightened_box_holds_every_point_above_threshold",
        ),
        why="Preparation._tighten: the tightened box loses its last layer of coarse boxes",
    ),
    # the grid's render kernel (issue 9: the first hit, always)
    Mutant(
        name="refinement-off",
        file="kernels/im_entry.cl",
        original="    if (refine_iters == 0)\n        return th;\n    return im_refine_true(",
        replacement="    return th;\n    return im_refine_true(",
        tests=("tests/render/test_engine.py::test_each_falloff_and_noise",),
        why="im_grid_hit: the interpolant's root is kept, never moved to F's",
    ),
    Mutant(
        name="sign-reset-per-cell",
        file="kernels/im_entry.cl",
        original="in = im_cubic_at(k, 1.0f) > 0.0f;",
        replacement="in = -1;",
        tests=("tests/kernels/test_sign_carry.py", "tests/render/test_first_hit.py"),
        why="im_render_grid: the ray forgets its side after each alive cell, so a sign change "
        "between two cells (the README's exit-surface pixel) is lost",
    ),
    Mutant(
        name="cubic-without-extrema",
        file="kernels/im_trace.cl",
        original="float hi = piece == 0 ? e0 : (piece == 1 ? e1 : 1.0f);",
        replacement="float hi = 1.0f;",
        tests=("tests/kernels/test_roots.py",),
        why="im_cubic_first_root: only the cell's end values are compared, so two roots between "
        "end values of one sign are lost",
    ),
    Mutant(
        name="refine-window-from-segment",
        file="kernels/im_config.h",
        original="#define IM_SEARCH_STEP (1.0f / 32.0f)",
        replacement="#define IM_SEARCH_STEP (1.0f / 4096.0f)",
        tests=("tests/kernels/test_roots.py",),
        why="im_refine_true: a search window far smaller than a cell declares a true root "
        "cells away spurious (the corner-clipping ray)",
    ),
    Mutant(
        name="no-miss-ignores-maybe",
        file="kernels/im_entry.cl",
        original="int maybe = ((bm[li >> 5] | bm[2 * IM_MASK_WORDS + (li >> 5)]) & bit) != 0;",
        replacement="int maybe = (bm[li >> 5] & bit) != 0;",
        tests=("tests/render/test_no_miss.py",),
        why="no-miss mode: cells whose corners agree but whose bound admits a crossing are "
        "skipped, so a blob between lattice corners is lost",
    ),
    Mutant(
        name="lipschitz-quartered",
        file="kernels/im_segment.cl",
        original="lam += s * 2.0f * sqrt(wl)",
        replacement="lam += s * 0.5f * sqrt(wl)",
        tests=("tests/kernels/test_lipschitz.py",),
        why="im_segment_bounds: a bound a quarter of the slope lets segment tracing step over "
        "a crossing",
    ),
    Mutant(
        name="curvature-quartered",
        file="kernels/im_segment.cl",
        original="m2 += s * 2.0f * wl",
        replacement="m2 += s * 0.5f * wl",
        tests=("tests/kernels/test_lipschitz.py",),
        why="im_segment_bounds: a bound on |F''| a quarter of the truth makes the second-order "
        "safe step longer than safe",
    ),
    Mutant(
        name="monotone-reach-newton",
        file="kernels/im_segment.cl",
        original="float h = 2.0f * a / (sqrt(disc) - u) * 1.001f",
        replacement="float h = a / (-u) * 1.001f",
        tests=("tests/kernels/test_lipschitz.py",),
        why="im_monotone_reach: Newton's distance instead of the model's reach can end the "
        "bracket before F's root, so the trace takes a later root or none",
    ),
    Mutant(
        name="graze-at-interpolant",
        file="kernels/im_entry.cl",
        original="    if ((g0 > 0.0f) == before) {\n",
        replacement="    if ((g0 > 0.0f) == before) {\n        return -1.0f;\n",
        tests=("tests/render/test_engine.py::test_each_falloff_and_noise",),
        why="im_grid_graze: F probed only at the interpolant's closest approach, which can be "
        "a good part of a cell from F's own on a smooth silhouette: grazing hits are lost",
    ),
    Mutant(
        name="coarse-skips-stored",
        file="kernels/im_entry.cl",
        original="} else if (to_out > od.t) {",
        replacement="} else if (to_out > od.t && (od.cell.x & 1) == 0) {",
        tests=("tests/render/test_engine.py", "tests/render/test_first_hit.py"),
        why="im_render_grid: every other column of mixed coarse cells crossed without walking "
        "its bricks loses the surface in them",
    ),
    Mutant(
        name="block-halves-swapped",
        file="kernels/im_grid.cl",
        original="im_lanes_t qn = (((c & 1) ? nx1 : nx0)",
        replacement="im_lanes_t qn = (((c & 1) ? nx0 : nx1)",
        tests=("tests/kernels/test_bounds.py::test_block_bounds_hold_every_sample_of_each_cell",),
        why="im_block_cell_bounds: a cell bounded by its neighbour's nearest distances along x "
        "can rule out a crossing it holds, so the no-miss test drops a maybe cell",
    ),
    Mutant(
        name="newton-unconfirmed",
        file="kernels/im_trace.cl",
        original="    if ((ga > 0.0f) != before || (gb > 0.0f) == before)\n        return -1.0f;\n",
        replacement="",
        tests=(
            "tests/render/test_first_hit.py",
            "tests/kernels/test_roots.py",
            "tests/render/test_engine.py::test_each_falloff_and_noise",
        ),
        why="im_newton_root: Newton's point is taken for F's root without the sign change "
        "that confirms it, so a spurious crossing of the interpolant becomes a hit",
    ),
    Mutant(
        name="cleared-cell-error-too-small",
        file="kernels/im_entry.cl",
        original="float s = 0.375f * h * h * 1.001f;",
        replacement="float s = 0.01f * h * h * 1.001f;",
        tests=("tests/kernels/test_bounds.py::test_no_miss_cleared_cells_keep_their_sign",),
        why="im_interpolation_error: a bound 37x too small clears cells next to the surface "
        "where F crosses T (and lets rays skip alive cells), so the no-miss mode never traces "
        "them",
    ),
    Mutant(
        name="curvature-soft-core-too-shallow",
        file="kernels/im_segment.cl",
        original="return (float2)(-3.0f * (1.0f - qn) * (1.0f - qn),",
        replacement="return (float2)(-0.3f * (1.0f - qn) * (1.0f - qn),",
        tests=("tests/kernels/test_bounds.py::"
               "test_axis_curvature_bounds_hold_every_second_difference",),
        why="im_d2k_axis_bounds: soft's concave core bounded 10x too shallow, so F may rise "
        "further above the interpolant than the no-miss tests allow",
    ),
]


class Refused(Exception):
    pass


def _git_clean(path: str) -> bool:
    r = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", path], cwd=ROOT)
    return r.returncode == 0


def check_targets(mutants: list[Mutant]) -> None:
    """Every target committed and unmodified, every snippet present exactly once."""
    for path in sorted({m.file for m in mutants}):
        if not (ROOT / path).is_file():
            raise Refused(f"{path}: no such file")
        if not _git_clean(path):
            raise Refused(f"{path} has uncommitted changes: commit or wait, then rerun")
    for m in mutants:
        text = (ROOT / m.file).read_text()
        n = text.count(m.original)
        if n != 1:
            raise Refused(f"{m.name}: the snippet occurs {n} times in {m.file} (must be once)")
        if m.original == m.replacement:
            raise Refused(f"{m.name}: the replacement equals the original")


_FAILED = re.compile(r"^(FAILED|ERROR) (\S+)")


def run_tests(tests: tuple[str, ...], env: dict[str, str], timeout: float):
    """(pytest return code, first FAILED node id, first ERROR node id, seconds, output)."""
    cmd = [
        str(ROOT / ".venv/bin/python"),
        "-m",
        "pytest",
        "-x",
        "-q",
        "-p",
        "no:cacheprovider",
        *tests,
    ]
    t = time.perf_counter()
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        out, _ = proc.communicate(timeout=timeout)
        rc = proc.returncode
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        rc = None
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    failed = error = None
    for line in out.splitlines():
        m = _FAILED.match(line)
        if m and m.group(1) == "FAILED" and failed is None:
            failed = m.group(2)
        elif m and m.group(1) == "ERROR" and error is None:
            error = m.group(2)
    return rc, failed, error, time.perf_counter() - t, out


def restore(path: Path, original: str, mutated: str, m: Mutant) -> None:
    """Puts the original text back. Should someone have edited the file meanwhile, only the
    mutated snippet is reverted, keeping their edit."""
    current = path.read_text()
    if current == mutated:
        path.write_text(original)
    elif current == original:
        pass
    elif current.count(m.replacement) == 1:
        path.write_text(current.replace(m.replacement, m.original))
        print(f"WARNING: {m.file} changed during the run; reverted only the mutant's snippet")
    else:
        raise RuntimeError(f"{m.file} changed during the run and the mutant cannot be undone")


def run_mutant(m: Mutant, env: dict[str, str], timeout: float, verbose: bool) -> dict:
    path = ROOT / m.file
    original = path.read_text()
    if original.count(m.original) != 1:
        raise Refused(f"{m.name}: the snippet no longer occurs exactly once in {m.file}")
    mutated = original.replace(m.original, m.replacement)
    try:
        path.write_text(mutated)
        rc, failed, error, secs, out = run_tests(m.tests, env, timeout)
    finally:
        restore(path, original, mutated, m)
    if rc is None:
        status, by = "killed", f"(timeout after {timeout:.0f} s)"
    elif rc == 0:
        status, by = "survived", "-"
    elif rc == 1 and failed:
        status, by = "killed", failed
    else:
        status, by = "broken", error or f"(pytest exit {rc})"
    if verbose or status == "broken":
        print(out[-4000:])
    return {"name": m.name, "file": m.file, "status": status, "by": by, "seconds": secs}


def print_table(rows: list[dict]) -> None:
    heads = ("mutant", "file", "result", "killed by", "s")
    cells = [(r["name"], r["file"], r["status"], r["by"], f"{r['seconds']:.1f}") for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    print(fmt.format(*heads))
    print(fmt.format(*("-" * w for w in widths)))
    for c in cells:
        print(fmt.format(*c))


def _sigterm(signum, frame):  # let the finally blocks restore the file
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument(
        "--no-baseline",
        action="store_true",
        help="skip the check that the mutants' tests pass on the unmutated sources",
    )
    ap.add_argument(
        "--shared-cache",
        action="store_true",
        help="use the user's pyopencl/PoCL kernel caches instead of a temporary one",
    )
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run")
    ap.add_argument("-v", "--verbose", action="store_true", help="show pytest's output")
    args = ap.parse_args(argv)

    mutants = MUTANTS
    if args.only:
        unknown = set(args.only) - {m.name for m in MUTANTS}
        if unknown:
            ap.error(f"unknown mutants: {', '.join(sorted(unknown))}")
        mutants = [m for m in MUTANTS if m.name in args.only]
    if args.list:
        for m in mutants:
            print(f"{m.name:30s} {m.file:26s} {m.why}\n{'':30s} tests: {' '.join(m.tests)}")
        return 0

    signal.signal(signal.SIGTERM, _sigterm)
    try:
        check_targets(mutants)
    except Refused as e:
        print(f"mutants: refused: {e}", file=sys.stderr)
        return 2

    with tempfile.TemporaryDirectory(prefix="isomarch-mutants-") as tmp:
        env = dict(os.environ)
        if not args.shared_cache:
            env["XDG_CACHE_HOME"] = tmp
            env.pop("POCL_CACHE_DIR", None)
        if not args.no_baseline:
            tests = tuple(dict.fromkeys(t for m in mutants for t in m.tests))
            rc, failed, error, secs, out = run_tests(tests, env, args.timeout)
            if rc != 0:
                print(out[-4000:])
                print(
                    f"mutants: refused: the tests fail on the unmutated sources "
                    f"({failed or error or f'pytest exit {rc}'})",
                    file=sys.stderr,
                )
                return 2
            print(f"baseline: {len(tests)} test paths pass unmutated ({secs:.1f} s)")
        rows = []
        try:
            for m in mutants:
                try:
                    rows.append(run_mutant(m, env, args.timeout, args.verbose))
                except Refused as e:
                    print(f"mutants: refused: {e}", file=sys.stderr)
                    return 2
                r = rows[-1]
                print(f"{r['name']}: {r['status']} {r['by']} ({r['seconds']:.1f} s)", flush=True)
        finally:
            dirty = [f for f in sorted({m.file for m in mutants}) if not _git_clean(f)]
            if dirty:
                print(f"WARNING: not restored to the commit: {', '.join(dirty)}", file=sys.stderr)
    print()
    print_table(rows)
    bad = [r for r in rows if r["status"] != "killed"]
    if bad:
        print(
            f"\n{len(bad)} of {len(rows)} mutants not killed: {', '.join(r['name'] for r in bad)}"
        )
        return 1
    print(f"\nall {len(rows)} mutants killed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
