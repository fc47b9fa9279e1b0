"""Read C3D files with ezc3d and report what it sees (run in the ezc3d venv, not the bpy one).

Usage: python _ezc3d_probe.py OUT_DIR FILE.c3d ...
For each file, OUT_DIR/<stem>.npy gets the points as (frames, points, 3) float64 and
OUT_DIR/<stem>.res.npy the residuals (frames, points); one JSON line on stdout gives
{"files": {name: {labels, rate, frames, first_frame, units, analog_used, error}}}.
"""

import json
import pathlib
import sys

import ezc3d
import numpy as np


def probe(path: pathlib.Path, out: pathlib.Path) -> dict:
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:  # noqa: BLE001 - any refusal is reported: the test says which file and why
        return {"error": f"{type(e).__name__}: {e}"}
    point = c["parameters"]["POINT"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, points, frames)
    res = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)  # (1, points, frames)
    np.save(out / f"{path.stem}.npy", np.ascontiguousarray(pts[:3].transpose(2, 1, 0)))
    np.save(out / f"{path.stem}.res.npy", np.ascontiguousarray(res[0].T))
    return {
        "labels": [str(s) for s in point["LABELS"]["value"]],
        "rate": float(point["RATE"]["value"][0]),
        "frames": int(pts.shape[2]),
        "first_frame": int(c["header"]["points"]["first_frame"]),
        "units": [str(s) for s in point["UNITS"]["value"]] if "UNITS" in point else None,
        "analog_used": int(c["parameters"]["ANALOG"]["USED"]["value"][0]),
        "error": None,
    }


def main(argv) -> None:
    out = pathlib.Path(argv[1])
    files = {pathlib.Path(p).name: probe(pathlib.Path(p), out) for p in argv[2:]}
    print(json.dumps({"ezc3d": getattr(ezc3d, "__version__", "?"), "files": files}))


if __name__ == "__main__":
    main(sys.argv)
