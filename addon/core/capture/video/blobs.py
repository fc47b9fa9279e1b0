"""Blobs of a search mask: their boxes, and a square frame patch per blob with its own, grown and
background masks, all in one stack (numpy + OpenCV, no per-blob Python work but the slicing)."""

from __future__ import annotations

import numpy as np


def find_boxes(cv2, mask):
    """(x, y, width, height) int arrays of the blobs of a binary mask, from their outer contours.

    Contours are the quickest way to the boxes of a mostly empty mask; RETR_CCOMP keeps every
    outer contour (a dot can sit in the hole of a ring, e.g. a halo around the face).
    """
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, z
    contours = [c for c, h in zip(contours, hier[0]) if h[3] < 0]
    lengths = np.fromiter((len(c) for c in contours), dtype=np.int64, count=len(contours))
    pts = np.concatenate(contours).reshape(-1, 2).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    x0 = np.minimum.reduceat(pts[:, 0], starts)
    y0 = np.minimum.reduceat(pts[:, 1], starts)
    return (
        x0,
        y0,
        np.maximum.reduceat(pts[:, 0], starts) - x0 + 1,
        np.maximum.reduceat(pts[:, 1], starts) - y0 + 1,
    )


def blob_patches(cv2, frame, mask, boxes, s, origin, size):
    """A square frame patch per blob, all of one size S, and its masks: frame pixels, a search mask
    of s x s frame pixels per search pixel, boxes (K, 4) search pixels, origin the search area's frame
    x and y, size its search width and height.

    Returns (pixels (K, S, S, 3), the blob's own mask pixels, those grown by the anti-aliased
    rim, the background band around them (all (K, S, S) bool), the patches' frame x and y,
    the blobs' areas in search pixels, whether the rim meets another blob (K,)).
    """
    x0, y0 = origin
    det_w, det_h = size
    bx, by, bw, bh = boxes.T
    pad = s + 1  # the rim below the threshold, and a pixel more
    ring = 2  # background pixels around that
    margin = -(-(pad + ring) // s)  # search pixels around the box: rim plus background
    Sd = int(max(bw.max(), bh.max()) + 2 * margin)
    Sd = min(Sd, det_w, det_h)
    S = Sd * s
    # Patches inside the searched area (shifted inward at its edges, so every slice is whole).
    px = np.clip(bx + bw // 2 - Sd // 2, 0, det_w - Sd)
    py = np.clip(by + bh // 2 - Sd // 2, 0, det_h - Sd)
    ox, oy = x0 + px * s, y0 + py * s
    pix = np.stack([frame[y : y + S, x : x + S] for y, x in zip(oy.tolist(), ox.tolist())])
    mk = np.stack([mask[y : y + Sd, x : x + Sd] for y, x in zip(py.tolist(), px.tolist())]).astype(bool)
    ar_d = np.arange(Sd)
    in_c = (ar_d[None, :] >= (bx - px)[:, None]) & (ar_d[None, :] < (bx - px + bw)[:, None])
    in_r = (ar_d[None, :] >= (by - py)[:, None]) & (ar_d[None, :] < (by - py + bh)[:, None])
    own_d = mk & in_r[:, :, None] & in_c[:, None, :]
    area = own_d.sum(axis=(1, 2)).astype(np.float64)
    other_d = mk & ~own_d
    if s > 1:
        own = np.repeat(np.repeat(own_d, s, axis=1), s, axis=2)
        other = np.repeat(np.repeat(other_d, s, axis=1), s, axis=2)
    else:
        own, other = own_d, other_d
    grown = dilate_patches(cv2, own, pad)
    touch = (grown & other).any(axis=(1, 2))
    grown &= ~other
    # The background: a band of `ring` pixels around the grown blob (patches are as large as
    # the frame's largest blob; farther pixels may be another feature).
    ar_f = np.arange(S)
    lo_c, hi_c = (bx - px) * s - pad - ring, (bx - px + bw) * s + pad + ring
    lo_r, hi_r = (by - py) * s - pad - ring, (by - py + bh) * s + pad + ring
    band = ((ar_f[None, :] >= lo_r[:, None]) & (ar_f[None, :] < hi_r[:, None]))[:, :, None] & (
        (ar_f[None, :] >= lo_c[:, None]) & (ar_f[None, :] < hi_c[:, None])
    )[:, None, :]
    bgm = band & ~grown & ~other
    return pix, own, grown, bgm, ox, oy, area, touch


def dilate_patches(cv2, mask, r):
    """Square dilation of each (S, S) patch of a (K, S, S) stack by r pixels."""
    if r <= 0:
        return mask
    K, S, _ = mask.shape
    # The patches one under another with r empty rows between, so none grows into the next.
    tall = np.zeros((K, S + r, S), dtype=np.uint8)
    tall[:, :S] = mask
    out = cv2.dilate(tall.reshape(K * (S + r), S), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    return out.reshape(K, S + r, S)[:, :S].astype(bool)


def cell_indices(xy, coarse_shape, s, origin, size):
    """(K, 9, 2) row and column of the coarse cells (a grid of coarse_shape over the search area of
    size (width, height) search pixels, s frame pixels each, from origin) around each frame centre
    xy (K, 2), its own cell first."""
    ch, cw = coarse_shape
    xd = (xy[:, 0] - origin[0] + 0.5) / s
    yd = (xy[:, 1] - origin[1] + 0.5) / s
    ci = np.floor(yd * ch / size[1]).astype(np.int64)
    cj = np.floor(xd * cw / size[0]).astype(np.int64)
    off = np.array([0, -1, 1])
    ii = np.clip(ci[:, None, None] + off[None, :, None], 0, ch - 1)
    jj = np.clip(cj[:, None, None] + off[None, None, :], 0, cw - 1)
    ii, jj = np.broadcast_arrays(ii, jj)
    return np.stack([ii.reshape(len(xy), -1), jj.reshape(len(xy), -1)], axis=-1)
