"""Reproducible studies (run as scripts: `python benchmarks/<name>.py`) and what they share."""

import csv
from pathlib import Path
from typing import Any, Iterable, Sequence


def write_csv(path: str | Path, columns: Sequence[str], rows: Iterable[dict[str, Any]],
              float_format: str | None = None) -> Path:
    """Write `rows` to the CSV file `path` (its folder created if missing): the `columns` in order,
    other keys left out; floats formatted with `float_format` (e.g. ".6g") if given. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: format(v, float_format) if float_format and isinstance(v, float) else v
                             for c, v in row.items()})
    return path
