"""Fuzzing every reader: random bytes and mutated valid files, a bounded time per reader.

Each reader runs in a child process with a hard timeout, so that a hang or runaway memory
fails the test instead of stalling the run; the child reports every exception that is not
the project's :class:`InputError` (or a success on garbage that returns a wrong shape).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SECONDS_PER_READER = 1.5
"""Fuzzing time per reader in the default run (the slow run uses ten times as much)."""

MIN_CASES = 9
"""Cases every reader gets whatever the time (three of each mode), so that a loaded machine
makes the run longer, not emptier."""

READERS = ("image", "tiff", "ply", "ply_ascii", "las", "satnerf", "colmap", "colmap_images",
           "onnx", "checkpoint")

_CHILD = textwrap.dedent('''
    import json, random, sys, time, traceback, warnings
    from pathlib import Path
    import numpy as np
    warnings.simplefilter("ignore")
    sys.path.insert(0, sys.argv[4])
    from guarantee_seeds import make_seed, read_with
    from o2g_warp.errors import InputError

    kind, seconds, work = sys.argv[1], float(sys.argv[2]), Path(sys.argv[3])
    min_cases = int(sys.argv[5])
    seed_path = make_seed(kind, work)
    seed = seed_path.read_bytes()
    read_with(kind, seed_path)  # the valid seed is accepted (and the reader's imports warm)
    rng = random.Random(0)
    failures, n = [], 0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or n < min_cases:
        mode = n % 3
        if mode == 0:
            data = rng.randbytes(rng.randint(0, 600))
        elif mode == 1:
            data = bytearray(seed)
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            data = bytes(data)
        else:
            data = seed[:rng.randrange(len(seed) + 1)]
        seed_path.write_bytes(data)
        n += 1
        try:
            read_with(kind, seed_path)
        except InputError:
            pass
        except Exception as e:
            failures.append(f"{type(e).__name__}: {str(e)[:200]} (mode {mode}, "
                            f"{len(data)} bytes)")
            if len(failures) >= 5:
                break
    print(json.dumps({"cases": n, "failures": failures}))
''')


def _fuzz(kind: str, seconds: float, tmp_path: Path) -> dict:
    here = Path(__file__).parent
    proc = subprocess.run([sys.executable, "-c", _CHILD, kind, str(seconds), str(tmp_path),
                           str(here), str(MIN_CASES)], capture_output=True, text=True,
                          timeout=seconds + 90)
    assert proc.returncode == 0, f"{kind}: the reader crashed: {proc.stderr[-1500:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("kind", READERS)
def test_fuzz_reader_gives_only_clean_errors(kind: str, tmp_path: Path) -> None:
    out = _fuzz(kind, SECONDS_PER_READER, tmp_path)
    assert out["cases"] >= MIN_CASES
    assert not out["failures"], f"{kind}: {out['failures']}"


@pytest.mark.slow
@pytest.mark.parametrize("kind", READERS)
def test_fuzz_reader_longer(kind: str, tmp_path: Path) -> None:
    out = _fuzz(kind, 10 * SECONDS_PER_READER, tmp_path)
    assert not out["failures"], f"{kind}: {out['failures']}"
