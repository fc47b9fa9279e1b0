"""How much a pixel looks like a dot against the skin around it (0-255): brightness, its V (the
brightest channel) above the skin's; colour, the largest channel difference from the skin's colour
at the pixel's own brightness (shading scales all channels alike, so skin in shadow is still skin;
a green, blue or yellow dot is not), less how much darker than the skin the pixel is (pupils,
nostrils, brows: dark, and their little colour is noise). Mode 'color' weighs that by the pixel's
nearness to the wanted colour. Whole images with OpenCV, given colours with numpy.
"""

from __future__ import annotations

import numpy as np


def markerness_image(cv2, small, chroma, bv, mode, target, buf, bright=True):
    """uint8 image (a new array): the markerness of the pixels of small (h, w, 3 BGR uint8) against the
    skin's chroma (h, w, 3: brightest channel 255) and brightness bv (h, w) at each; buf(name, shape)
    gives reusable scratch arrays. bright=False ('auto' once a coloured paint is learned): colour
    only, and none for pixels greyer than their skin."""
    hw = small.shape[:2]
    b, g, r = cv2.split(small, [buf("b", hw), buf("g", hw), buf("r", hw)])
    v = cv2.max(cv2.max(b, g, dst=buf("v", hw)), r, dst=buf("v", hw))
    if mode == "bright":
        return cv2.subtract(v, bv)
    if mode == "dark":
        return cv2.subtract(bv, v)
    # How grey each pixel is (255 = grey), before b, g, r are reused: only grey darkness
    # (pupils, nostrils, brows, hair) is discounted, not a dull paint's.
    grey = cv2.subtract(v, cv2.min(cv2.min(b, g, dst=buf("mn", hw)), r, dst=buf("mn", hw)), dst=buf("mn", hw))
    grey = cv2.subtract(255, cv2.divide(grey, v, dst=grey, scale=255.0), dst=grey)
    v3 = cv2.merge([v, v, v], dst=buf("v3", hw + (3,)))
    skin = cv2.multiply(chroma, v3, dst=buf("skin", hw + (3,)), scale=1.0 / 255.0)
    diff = cv2.absdiff(small, skin, dst=buf("diff", hw + (3,)))
    db, dg, dr = cv2.split(diff, [b, g, r])
    e = cv2.max(cv2.max(db, dg, dst=db), dr, dst=db)
    darker = cv2.subtract(bv, v, dst=buf("darker", hw))
    if mode == "color":
        # Weighed by nearness to the wanted colour: 1 at its chroma, 0 from 40% of the
        # brightness away (green paint is not blue paint, however far both are from skin);
        # darkness discounted as much as the wanted colour is grey (a named colour is paint).
        tb, tg, tr = (float(x) for x in target)
        want = cv2.multiply(v3, (tb, tg, tr, 0.0), dst=skin)
        ab, ag, ar = cv2.split(cv2.absdiff(small, want, dst=diff), [dg, dr, buf("a", hw)])
        a = cv2.divide(cv2.max(cv2.max(ab, ag, dst=ab), ar, dst=ab), v, dst=ab, scale=255.0)
        near = cv2.subtract(255, cv2.multiply(a, 2.5, dst=a), dst=a)
        discount = cv2.multiply(darker, 1.0 - (max(target) - min(target)), dst=darker)
        return cv2.multiply(cv2.subtract(e, discount, dst=e), near, scale=1.0 / 255.0)
    discount = cv2.multiply(darker, grey, dst=darker, scale=1.0 / 255.0)
    colour = cv2.subtract(e, discount, dst=e)
    if bright:
        return cv2.max(cv2.subtract(v, bv, dst=buf("bright", hw)), colour)
    # Greyer than the skin around (the eye's white): no mix of a coloured paint and that skin; a
    # quarter of the way to grey takes it all.
    cb, cg, cr = cv2.split(chroma, [buf("cb", hw), buf("cg", hw), buf("cr", hw)])
    over = cv2.subtract(grey, cv2.min(cv2.min(cb, cg, dst=cb), cr, dst=cb), dst=grey)
    weight = cv2.subtract(255, cv2.multiply(over, 4.0, dst=over), dst=over)
    return cv2.multiply(colour, weight, scale=1.0 / 255.0)


def markerness_of(colour, skin, mode, target):
    """The markerness of given colours against given skin colours (float BGR, ..., 3)."""
    x = np.asarray(colour, dtype=np.float64)
    bg = np.asarray(skin, dtype=np.float64)
    v = x.max(-1)
    bv = bg.max(-1)
    if mode == "bright":
        return v - bv
    if mode == "dark":
        return bv - v
    chroma = bg / np.maximum(bv, 1.0)[..., None]
    e = np.abs(x - chroma * v[..., None]).max(-1)
    darker = np.maximum(bv - v, 0.0)
    if mode == "color":
        a = np.abs(x - target * v[..., None]).max(-1) / np.maximum(v, 1.0)
        discount = darker * (1.0 - (target.max() - target.min()))
        return np.maximum(e - discount, 0.0) * np.clip(1.0 - 2.5 * a, 0.0, 1.0)
    grey = x.min(-1) / np.maximum(v, 1.0)
    return np.maximum(v - bv, e - darker * grey)
