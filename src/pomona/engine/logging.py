"""Training logs: JSONL (one record per line), CSV (same records, fixed columns), TensorBoard (optional).

Only the main process writes. On resume, records from iterations after the checkpoint (written by
the interrupted run before it stopped) are dropped, so the logs describe one consistent run.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

from pomona.utils.io import atomic_write_text

__all__ = ["MetricLogger"]


class MetricLogger:
    """Append records ``{"iteration", "epoch", "lr", "loss", ...}`` to ``metrics.jsonl`` and ``metrics.csv``.

    Args:
        out_dir: the run's folder.
        enabled: False on non-main processes (everything becomes a no-op).
        tensorboard: also write TensorBoard scalars when ``torch.utils.tensorboard`` is importable.
        resume_iteration: drop earlier-written records with ``iteration`` beyond this one.
    """

    def __init__(self, out_dir: Path, enabled: bool = True, tensorboard: bool = False,
                 resume_iteration: Optional[int] = None):
        self.enabled = enabled
        self.jsonl = Path(out_dir) / "metrics.jsonl"
        self.csv = Path(out_dir) / "metrics.csv"
        self.records: List[Dict[str, Any]] = []
        self._tb = None
        if not enabled:
            return
        if resume_iteration is not None and self.jsonl.is_file():
            for line in self.jsonl.read_text(encoding="utf-8").splitlines():
                if line.strip():
                    rec = json.loads(line)
                    if rec.get("iteration", 0) <= resume_iteration:
                        self.records.append(rec)
        self._rewrite()
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(Path(out_dir) / "tensorboard"))
            except ImportError:
                self._tb = None  # optional: the JSONL/CSV logs carry the same numbers

    def _columns(self) -> List[str]:
        columns: List[str] = []
        for rec in self.records:
            columns += [k for k in rec if k not in columns]
        return columns

    def _csv_text(self) -> str:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self._columns(), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(self.records)
        return buffer.getvalue()

    def _rewrite(self) -> None:
        atomic_write_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in self.records))
        atomic_write_text(self.csv, self._csv_text() if self.records else "")

    def log(self, record: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        record = {k: (float(v) if hasattr(v, "__float__") and not isinstance(v, (int, str)) else v)
                  for k, v in record.items()}
        new_columns = any(k not in self._columns() for k in record)
        self.records.append(record)
        with open(self.jsonl, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record) + "\n")
        if new_columns:  # a new column (e.g. the first validation record) means a new CSV header
            atomic_write_text(self.csv, self._csv_text())
        else:
            with open(self.csv, "a", encoding="utf-8", newline="") as fh:
                csv.DictWriter(fh, fieldnames=self._columns(), extrasaction="ignore").writerow(record)
        if self._tb is not None:
            step = int(record.get("iteration", 0))
            for key, value in record.items():
                if isinstance(value, float):
                    self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
