"""Run a study and die by SIGKILL at a chosen point (the fault suite, tests/test_store.py).

    python -m tests.fault_driver STUDY OUT MODE K [--resume]

MODE:
    after_chunk  die right after chunk K is saved;
    in_write     die while chunk K's part is being written (half its bytes on disk);
    in_final     die while the result file is being written (after its first row group);
    none         do not die.
"""

from __future__ import annotations

import os
import signal
import sys

import pyarrow.parquet as pq

import ndsweep


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def main() -> None:
    study, out, mode, k = sys.argv[1:5]
    chunk = int(k)
    write_table, writer = pq.write_table, pq.ParquetWriter

    def cut_write(table, where, **options):
        write_table(table, where, **options)
        if mode == "in_write" and os.path.basename(where).startswith(f".chunk_{chunk:06d}"):
            size = os.path.getsize(where)
            os.truncate(where, size // 2)
            _die()

    class CutWriter(writer):  # type: ignore[misc, valid-type]
        def write_table(self, table, *args, **kwargs):
            super().write_table(table, *args, **kwargs)
            if mode == "in_final":
                _die()

    pq.write_table, pq.ParquetWriter = cut_write, CutWriter

    def on_chunk(i: int) -> None:
        if mode == "after_chunk" and i == chunk:
            _die()

    ndsweep.run_study(study, out, resume="--resume" in sys.argv, progress=False, on_chunk=on_chunk)


if __name__ == "__main__":
    main()
