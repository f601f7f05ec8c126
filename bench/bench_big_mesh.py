"""A mesh of millions of faces: refused from its header, or parsed within bounded memory.

Writes a real binary STL of tiled icospheres (``tests/_synthetic.py``) and runs
``prepare_object`` on it in a fresh child process per case, so each case's peak RSS is its
own: 2.1 M faces (over the default ``max_faces`` of 2 M: refused from the header, before
parsing) and 1.9 M faces (accepted: parsed, repaired and measured). Prints the median time of
each, the child's peak RSS and the ratio parse / refusal.

    python bench/bench_big_mesh.py [--refuse 2100000] [--accept 1900000] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests._synthetic


def _child(path: str) -> None:
    import resource

    from graspforge.stages import BadInput
    from graspforge.stages.mesh.objects import prepare_object

    data = Path(path).read_bytes()
    t0 = time.perf_counter()
    try:
        prepare_object(data, "stl", object_id="big", source="bench", path=path, units="m")
        outcome = "accepted"
    except BadInput as exc:
        outcome = f"refused: {exc}"
    seconds = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(json.dumps({"seconds": seconds, "peak_rss_mib": rss, "file_mib": len(data) / 2**20,
                      "outcome": outcome}))


def _case(path: Path, repeats: int) -> dict:
    runs = [json.loads(subprocess.run([sys.executable, __file__, "--child", str(path)], check=True,
                                      capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(repeats)]
    return {"seconds": statistics.median(r["seconds"] for r in runs),
            "peak_rss_mib": statistics.median(r["peak_rss_mib"] for r in runs),
            "file_mib": runs[0]["file_mib"], "outcome": runs[0]["outcome"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refuse", type=int, default=2_100_000, help="faces of the refused mesh")
    ap.add_argument("--accept", type=int, default=1_900_000, help="faces of the accepted mesh")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return _child(a.child)
    from tests._synthetic import binary_stl, tiled_spheres

    with tempfile.TemporaryDirectory() as tmp:
        out = {}
        for name, n in (("refuse", a.refuse), ("accept", a.accept)):
            path = Path(tmp) / f"{name}.stl"
            path.write_bytes(binary_stl(tiled_spheres(n)))
            out[name] = r = _case(path, a.repeats)
            print(f"{n:>9} faces, {r['file_mib']:6.1f} MiB file: {r['seconds']:7.3f} s median, child "
                  f"peak RSS {r['peak_rss_mib']:6.0f} MiB; {r['outcome'][:90]}")
    print(f"parse / refusal time: {out['accept']['seconds'] / out['refuse']['seconds']:.0f}x; "
          f"peak RSS of a refusal is the file's bytes plus the interpreter "
          f"(compare {out['refuse']['file_mib']:.0f} MiB)")


if __name__ == "__main__":
    main()
