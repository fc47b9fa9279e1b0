"""Does the capture look like a face? A full-body or prop capture aligns onto a face all the same (a
similarity always fits): this says so, in one warning line with what to do, from what a face capture is not.

- Names of body landmarks (Plug-in Gait's LKNE, RANK, C7 ..., spelled-out knees, elbows, shoulders): a
  face capture has none.
- The alignment's worst marker far off the surface: face captures leave every marker within a few per
  cent of the face size of it (the AnimFace takes on MediaPipe's and ICT-FaceKit's faces: 3.4-5.9 %);
  body captures 14-23 %.
- Their layout: the neutral markers' extents along their principal axes (a face about 1 : 0.75 : 0.4, a
  body 1 : 0.5 : 0.3), said in the warning for the user to judge, not decided on alone (a capture of the
  lips only is flat too).
"""

from __future__ import annotations

import re

import numpy as np

# Body landmarks: Plug-in Gait's and its kin's (L/R + KNE, ANK, HEE, TOE, MT5, ASI, PSI, FWT, BWT, THI, TIB,
# SHN, SHO, ELB, WRA/WRB, FIN, UPA, FRM, BAK/BAC), the trunk's (C7, T10, CLAV, STRN) and spelled-out joints.
# Head markers (LFHD ...) are a face capture's too, and are not in it.
_BODY = re.compile(
    r"(^|[^a-z])[lr]?(kne|ank|hee|toe|asi|psi|thi|tib|shn|sho|elb|wr[ab]|fin|upa|frm|bak|bac|fwt|bwt|mt5)\d*$"
    r"|^(c7|t10|clav|strn)$|knee|ankle|heel|hip|pelvi|thigh|shin|elbow|wrist|shoulder|sternum|spine|finger|foot",
    re.IGNORECASE,
)
BODY_SHARE = 1 / 3  # names: at least this share of the markers named as body landmarks
FAR = 0.10  # the worst marker this far off the surface (share of the face size) after the fit
_SHOWN = 4


def body_names(names) -> list:
    """The names among ``names`` that name body landmarks."""
    return [str(n) for n in names if _BODY.search(str(n).replace(".", "_").replace(" ", "_"))]


def layout_extents(neutral) -> np.ndarray:
    """(3,) the neutral markers' spread along their principal axes, over the largest (1, a, b)."""
    p = np.asarray(neutral, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 3:
        return np.ones(3)
    ev = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov((p - p.mean(axis=0)).T)), 0.0))[::-1]
    return ev / ev[0] if ev[0] > 0 else np.ones(3)


def not_a_face(names, neutral, residuals=None, face_size=None) -> str | None:
    """One warning line if the capture does not look like a face's (names of body landmarks, or the
    aligned markers' worst residual (M,) beyond FAR of the face size), else None."""
    why = []
    body = body_names(names)
    if len(body) >= max(1.0, BODY_SHARE * len(names)):
        shown = ", ".join(body[:_SHOWN]) + (", ..." if len(body) > _SHOWN else "")
        why.append(f"{len(body)} of {len(names)} are named like body landmarks ({shown})")
    if residuals is not None and face_size:
        r = np.asarray(residuals, dtype=np.float64) / face_size
        if np.isfinite(r).any() and np.nanmax(r) > FAR:
            i = int(np.nanargmax(r))
            why.append(f"the best fit leaves {names[i]} {100 * r[i]:.1f} % of the face size off its surface "
                       f"(a face capture's worst: a few per cent)")  # fmt: skip
    if not why:
        return None
    ext = layout_extents(neutral)
    return (
        f"the markers do not look like a face capture: {'; '.join(why)}; their layout is "
        f"1 : {ext[1]:.2f} : {ext[2]:.2f} (a face's about 1 : 0.75 : 0.4). A full-body or prop capture? "
        "Import the face's markers alone (Markers: their names), or use Align: None if they are on the face already"
    )
