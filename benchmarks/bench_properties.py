"""Loading large property sets: seconds to validate (and, with ``--file``, to read and parse) sets of CROP-like
properties, whose duplicate-name check was quadratic before issue 21 (30k properties took 63 s, 1M never finished).

    python benchmarks/bench_properties.py [--counts 10000 30000 100000 1000000] [--file]

Each property is what a CROP archive holds: 23 inputs, one forbidden action, a provenance of four fields. Prints,
per count, the seconds of ``property_set_from_dict`` on the parsed document (every box, action, name and text
checked) and the seconds per 100k properties, which stay flat when loading is linear; up to ``OLD_UP_TO``
properties, beside them the seconds of the duplicate-name check of before (``names.count`` per name) alone, the
reference; ``--file`` also times ``load_properties`` on the document written as JSON (read, decode, parse, validate).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from crop_verify.properties import load_properties, property_set_from_dict

INPUTS, ACTIONS = 23, 6
OLD_UP_TO = 30_000  # the quadratic check takes about a minute here


def old_duplicates(names: list[str]) -> list[str]:
    """The duplicate-name check before issue 21, quadratic in the number of names."""
    return sorted({n for n in names if names.count(n) > 1})


def document(count: int, seed: int = 0) -> dict:
    """A version-1 property set of ``count`` CROP-like properties (seeded)."""
    rng = np.random.default_rng(seed)
    lower = rng.uniform(0.0, 0.5, (count, INPUTS))
    upper = lower + rng.uniform(0.0, 0.5, (count, INPUTS))
    actions = rng.integers(0, ACTIONS, count)
    props = [{"name": f"crop_{i:07d}", "lower": lo, "upper": hi, "forbidden_actions": [int(a)], "source": "crop",
              "provenance": {"episode": i // 10, "step": i % 500, "env": "crop_verify/FixedObstacles-v1",
                             "refined": bool(i % 2)}}
             for i, (lo, hi, a) in enumerate(zip(lower.tolist(), upper.tolist(), actions))]
    return {"format": "crop-verify/properties", "version": 1, "input_size": INPUTS, "num_actions": ACTIONS,
            "properties": props}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[10_000, 30_000, 100_000, 1_000_000])
    parser.add_argument("--file", action="store_true", help="also time load_properties on the JSON file")
    args = parser.parse_args()
    for count in args.counts:
        doc = document(count)
        start = time.perf_counter()
        props = property_set_from_dict(doc)
        seconds = time.perf_counter() - start
        assert len(props) == count
        line = f"{count:>9,} properties: validated in {seconds:6.2f} s ({seconds / count * 1e5:.2f} s per 100k)"
        if count <= OLD_UP_TO:
            start = time.perf_counter()
            old_duplicates([p.name for p in props])
            line += f"; the old duplicate check alone {time.perf_counter() - start:6.2f} s"
        if args.file:
            with tempfile.TemporaryDirectory() as folder:
                path = Path(folder) / "properties.json"
                path.write_text(json.dumps(doc))
                size = path.stat().st_size
                del doc, props
                start = time.perf_counter()
                loaded = load_properties(path)
                line += f"; from a {size / 2**20:,.0f} MiB file in {time.perf_counter() - start:6.2f} s"
                assert len(loaded) == count
        print(line, flush=True)


if __name__ == "__main__":
    main()
