"""Where and how every benchmark writes its results: ``bench/results/<name>.json``, through a temporary file
that is renamed, so a benchmark killed mid-write never leaves half a results file."""

from __future__ import annotations

import json
import os
import pathlib


def write_results(report: dict, name: str, out: str | None, quick: bool) -> pathlib.Path | None:
    """Write ``report`` to ``out`` (default ``bench/results/<name>.json``); with ``quick`` and no ``out``, nothing:
    a --quick run checks the script, it is not a result to keep. Returns the path written, or None."""
    if out is None and quick:
        print("--quick: no JSON written (pass --out to write one)")
        return None
    path = pathlib.Path(out or pathlib.Path(__file__).resolve().parent / "results" / f"{name}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    return _write_json(path, report)


def _write_json(path: pathlib.Path, data: dict) -> pathlib.Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)
    return path


def merge_section(path: str | os.PathLike, section: str, report: dict) -> pathlib.Path:
    """Put ``report`` under ``section`` of the results file at ``path`` (kept otherwise), atomically: how the
    Reach and ReposeCube figures sit beside CartPole's in ``envs.json``."""
    path = pathlib.Path(path)
    data = json.loads(path.read_text()) if path.exists() else {}
    data[section] = report
    return _write_json(path, data)


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 5 or sys.argv[1] != "merge":
        print("usage: python bench/results_file.py merge RESULTS.json SECTION REPORT.json", file=sys.stderr)
        raise SystemExit(2)
    print(merge_section(sys.argv[2], sys.argv[3], json.loads(pathlib.Path(sys.argv[4]).read_text())))
