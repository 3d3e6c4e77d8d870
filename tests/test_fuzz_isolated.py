"""Every reader fuzzed in isolated worker processes, so that a hang or a memory blow-up fails the test instead
of the machine (issue 15): random-byte and JSON-key mutations as in test_formats_fuzz.py plus structured ones
(huge declared sizes, NaN / Inf / 1e400, nesting 10^3..10^5 deep, /dev/zero, /dev/urandom, FIFOs, path traversal,
huge ids, 65k-262k distinct label ids, wrong-unit depth scales, headers declaring huge images, real decompression
bombs). Each case may only end ``ok`` or ``refused`` (a PomonaError), within 10 s of CPU (30 s wall clock) and
2 GiB of address space over the worker's baseline, and no COCO / Labelme / VOC file may make pomona open a file
outside the dataset. The runner, the limits and the mutation families are in benchmarks/fuzz_hardening.py, whose
``--cases 20000`` run prints the full table; a failing case is rebuilt by the repro command in the message.

More cases locally: POMONA_FUZZ_ISOLATED_CASES=2000 pytest tests/test_fuzz_isolated.py
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import fuzz_hardening as fh  # noqa: E402

SEED = 2026
#: one case of every (reader, mutation family) pair, then this many drawn by the benchmark's weights
RANDOM_CASES = int(os.environ.get("POMONA_FUZZ_ISOLATED_CASES", "64"))


@pytest.fixture(scope="module")
def fuzz_results():
    specs = fh.stratified(1, SEED) + fh.plan(RANDOM_CASES, SEED + 1)
    results = list(fh.Runner(jobs=1, timeout=fh.DEFAULT_TIMEOUT, mem_gib=fh.DEFAULT_MEM_GIB).run(specs))
    assert len(results) == len(specs)
    return results


def _explain(results, outcomes) -> str:
    lines = []
    for g in fh.distinct(results, outcomes):
        seed = SEED if g["ids"][0] >= 1_000_000 else SEED + 1
        lines.append(f"{g['outcome']} {g['exc_type']} in {g['reader']}/{g['family']} x{g['count']} at {g['where']} "
                     f"(stage {g['stage']}): {g['message'][:160]!r} [{g['details'][0][:100]}]\n"
                     f"    python benchmarks/fuzz_hardening.py --seed {seed} --repro {g['ids'][0]} "
                     f"--reader {g['reader']} --family {g['family']}")
    return "\n".join(lines)


@pytest.mark.parametrize("reader", fh.READERS)
def test_reader_only_refuses_with_pomona_errors_in_bounded_time_and_memory(fuzz_results, reader):
    results = [r for r in fuzz_results if r["reader"] == reader]
    assert results
    bad = [r for r in results if r["outcome"] not in ("ok", "refused")]
    assert not bad, f"{len(bad)} of {len(results)} {reader} cases escaped, hung, blew memory, crashed or returned " \
                    f"broken output:\n" + _explain(results, fh.FAILURES)


def test_no_dataset_file_makes_pomona_read_outside_its_folder(fuzz_results):
    outside = [r for r in fuzz_results if r.get("outside")]
    assert not outside, "\n".join(f"{r['reader']}/{r['family']} case {r['id']} [{r.get('detail', '')[:80]}] opened "
                                  f"{r['outside'][0]}" for r in outside)


def test_the_runner_tells_every_outcome_apart():
    """The isolation itself: an escape, a NaN depth, a MemoryError (also one caught and re-raised as ours), a
    cv2 allocation failure, a busy and a blocked Python loop, a blocked and a busy C call that never lets the
    worker's timers fire, a SIGSEGV and an exit are each classified, and a worker that died or was killed is
    replaced for the next case."""
    order = ["ok", "refused", "escape", "bad_output", "memory", "memory_caught", "cv2_memory", "hang_cpu",
             "hang_python", "crash", "hang_c", "hang_c_busy", "exit", "ok"]
    specs = [{"id": i, "seed": 0, "reader": "_selftest", "family": f} for i, f in enumerate(order)]
    runner = fh.Runner(timeout=0.25, wall_timeout=3, grace=2, warmup=False)
    results = list(runner.run(specs))
    assert [r["outcome"] for r in results] == [fh.SELFTEST[f] for f in order]
    assert runner.restarts == 4  # after the SIGSEGV, the two killed C hangs and the exit
    assert results[4]["exc_type"] == "MemoryError" and results[2]["exc_type"] == "ValueError"
    assert "CPU" in results[7]["message"] and "wall clock" in results[8]["message"]
    assert results[9]["exc_type"] == "SIGSEGV"
    assert "without CPU" in results[10]["message"] and "of CPU" in results[11]["message"]
