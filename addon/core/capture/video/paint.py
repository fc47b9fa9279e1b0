"""What the dots of the neutral frame teach about the rest of the take: the paint (the direction of
each dot's colour difference from the skin around it, which neither shading nor motion blur changes)
and the skin (its chroma right around the dots). A candidate of another paint, or not on that skin
(a window's highlight, a coloured object in the room), is not a dot; on the neutral frame a candidate
far from the layout of the others is dropped as well, and each drop is said in words. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A candidate's colour difference is the paint's when its direction is within about 30 degrees of a dot's.
_PAINT_COS = 0.85
# A paint shared by fewer candidates than this fraction of the largest group's is no paint.
_FEW = 0.12
# Skin: some coarse cell around the candidate within this much chroma (each channel over the brightest).
_SKIN_TOL = 0.16
# Layout: farther than this many robust spreads from the dots' median, or this many median
# neighbour distances from its nearest dot.
_FAR_SPREADS = 3.0
_ISOLATED = 4.0
# Fewer candidates than this on the learning frame: too few to tell a layout or a majority.
_MIN_LEARN = 5
# A dot cut out of a bigger blob is whole with at least this fraction of the dots' contrast.
_WHOLE = 0.6
# Skin chromas kept for the later frames' check.
_MAX_SKINS = 6


@dataclass(frozen=True)
class Paint:
    """directions (P, 3): unit BGR colour differences of the learned dots from their skin; skin (S, 3):
    chroma of the skin around them (BGR over the brightest channel); radius: the dots' median half length;
    contrast: their median contrast."""

    directions: np.ndarray
    skin: np.ndarray
    radius: float
    contrast: float = 0.0

    def is_paint(self, u):
        """(K,) bool: colour differences u (K, 3, unit) of one of the learned paints."""
        if len(u) == 0:
            return np.zeros(0, dtype=bool)
        return (u @ self.directions.T).max(1) >= _PAINT_COS

    def pixels(self, px, bg):
        """(h, w) bool: pixels px (h, w, 3) whose colour difference from their skin bg points a learned
        paint's way (a mix of paint and skin still does, a mix with an eye's white does not)."""
        d = (px.astype(np.float64) - bg).reshape(-1, 3)
        d /= np.maximum(np.sqrt((d * d).sum(-1)), 1e-6)[:, None]
        return self.is_paint(d).reshape(px.shape[:2])

    def whole_dots(self, round_, major, contrast):
        """(K,) bool: round blobs of the learned dots' size and near their contrast (not a piece)."""
        r = self.radius
        return round_ & (contrast >= _WHOLE * self.contrast) & (major >= 0.7 * r) & (major <= 1.3 * r)

    def on_skin(self, cells):
        """(K,) bool: some coarse cell around each candidate (cells (K, C, 3) chroma) is the skin's."""
        if len(cells) == 0:
            return np.zeros(0, dtype=bool)
        return self.skin_cells(cells).any(1)

    def skin_cells(self, cells):
        """(K, C) bool: which coarse cells (cells (K, C, 3) chroma) are the skin's."""
        d = np.abs(cells[:, :, None, :] - self.skin[None, None]).max(-1)  # (K, C, S)
        return d.min(-1) <= _SKIN_TOL


def crowded(xy, dist):
    """(K,) bool: points (K, 2) nearer another than dist: pieces of one blob (a dot cut up by the lips'
    edge or by its motion), none of them surely its centre."""
    return near_any(xy, xy, dist, self_too=False)


def near_any(xy, other, dist, self_too=True):
    """(K,) bool: points xy (K, 2) nearer than dist to any of other (L, 2) (self_too=False: other is
    xy, each point itself left out)."""
    if len(xy) == 0 or len(other) == 0:
        return np.zeros(len(xy), dtype=bool)
    d = np.sqrt(((xy[:, None] - other[None]) ** 2).sum(-1))
    if not self_too:
        np.fill_diagonal(d, np.inf)
    return d.min(1) < dist


def cell_chroma(cells):
    """Chroma (each channel over the brightest) of BGR cells (..., 3)."""
    c = np.asarray(cells, dtype=np.float64)
    return c / np.maximum(c.max(-1, keepdims=True), 1.0)


def face_region(coarse_chroma, ij, skin, labels_of):
    """(K,) bool: candidates on the face, the one stretch of skin-coloured coarse cells that holds
    most of them (skin colour elsewhere, a chair or a wall, is apart from it).

    coarse_chroma (h, w, 3), ij (K, C, 2) the cells around each candidate, skin (3,) chroma;
    labels_of: the connected components of a (h, w) uint8 mask (cv2.connectedComponents)."""
    skinlike = (np.abs(coarse_chroma - skin).max(-1) <= _SKIN_TOL).astype(np.uint8)
    n, labels = labels_of(skinlike)
    lab = labels[ij[..., 0], ij[..., 1]]  # (K, C); 0 = not skin
    if n <= 1 or not (lab > 0).any():
        return np.zeros(len(ij), dtype=bool)
    votes = np.bincount(np.where(lab[:, :1] > 0, lab[:, :1], 0).ravel(), minlength=n)
    votes[0] = 0
    if votes.max() == 0:  # no candidate's own cell is skin: go by any of their cells
        votes = np.bincount(lab.ravel(), minlength=n)
        votes[0] = 0
    face = int(votes.argmax())
    return (lab == face).any(1)


def learn_paint(xy, u, major, cells, on_face=None, contrast=None):
    """The paint and skin of a frame's candidates, and which of them are dots.

    xy (K, 2) centres, u (K, 3) unit colour differences, major (K,) half lengths, cells (K, C, 3) the
    chroma of the coarse cells around each (the first its own); on_face: (K,) bool from face_region,
    or None to judge by the skin around each; contrast (K,) or None. Returns (Paint or None when too
    few candidates to learn from, keep (K,) bool, reasons: {index: why dropped}).
    """
    K = len(xy)
    keep = np.ones(K, dtype=bool)
    reasons = {}
    if K < _MIN_LEARN:
        return None, keep, reasons
    own = cells[:, 0]
    skin = np.median(own, axis=0)
    near = np.abs(cells - skin).max(-1).min(-1) <= _SKIN_TOL
    if on_face is not None:
        near &= on_face
    for k in np.flatnonzero(~near):
        reasons[int(k)] = "off the face (not on the stretch of skin around the other dots)"
    keep &= near
    # A colour no other candidate has, or only a few beside a large group of another paint:
    # highlights on the eyes and the nose, a coloured spot, not the paint.
    group = ((u @ u.T >= _PAINT_COS) & keep[None, :]).sum(1)
    lone = keep & (group < max(2.0, _FEW * group[keep].max()))
    for k in np.flatnonzero(lone):
        reasons[int(k)] = "of a colour few other dots have (a highlight or a coloured spot?)"
    keep &= ~lone
    far = _layout_outliers(xy, keep)
    for k in np.flatnonzero(far):
        reasons.setdefault(int(k), "far from the layout of the other dots")
    keep &= ~far
    if not keep.any():
        return None, np.ones(K, dtype=bool), {}
    skins = own[keep][:: max(1, -(-int(keep.sum()) // _MAX_SKINS))]  # a few suffice, and keep the check cheap
    c = 0.0 if contrast is None else float(np.median(contrast[keep]))
    paint = Paint(u[keep].copy(), skins, float(np.median(major[keep])), c)
    return paint, keep, reasons


def _layout_outliers(xy, keep):
    """(K,) bool: candidates far from the robust centre of the kept ones or isolated from them."""
    out = np.zeros(len(xy), dtype=bool)
    pts = xy[keep]
    if len(pts) < _MIN_LEARN:
        return out
    med = np.median(pts, axis=0)
    # One robust spread for both axes (a row of dots has none across it).
    spread = max(1.4826 * float(np.median(np.linalg.norm(pts - med, axis=1))), 1.0)
    far = np.linalg.norm(xy - med, axis=1) > _FAR_SPREADS * spread
    d = np.linalg.norm(xy[:, None] - pts[None], axis=-1)
    d[d == 0] = np.inf
    nn = d.min(1)
    typical = float(np.median(nn[keep]))
    isolated = nn > _ISOLATED * typical
    return far | isolated
