"""A flat-head screwdriver lying on its chunky two-tone handle: steel shaft, chrome ferrule, black butt with a hang hole."""
from __future__ import annotations

from .model import Material, ObjectModel, Part, assemble, rot
from .skins import circle, cube_face_images, noise, poly, rect, star, stripes, text

RED, YELLOW, BLACK = (205, 35, 30), (250, 200, 20), (25, 25, 28)
HL, HW, HH = 0.05, 0.022, 0.021      # handle half-extents
Z0 = HH                              # height of the shaft axis


def build() -> ObjectModel:
    """The screwdriver model (about 0.17 kg), grasped on the flat top of the handle."""
    along_x = rot("y", 90)
    parts = [
        Part("handle", "box", (HL, HW, HH), (0, 0, HH), 0.115, "handle"),
        Part("butt", "box", (0.005, HW + 0.001, HH), (-HL - 0.004, 0, HH), 0.008, "butt"),
        Part("ferrule", "cylinder", (0.012, 0.008), (HL + 0.007, 0, Z0), 0.012, "chrome", along_x),
        Part("shaft", "cylinder", (0.0035, 0.05), (HL + 0.065, 0, Z0), 0.03, "steel", along_x),
        Part("blade", "box", (0.008, 0.0045, 0.0012), (HL + 0.123, 0, Z0), 0.002, "steel"),
    ]
    materials = [Material("handle", specular=0.4, shininess=0.5, texture="cube"),
                 Material("butt", specular=0.2, texture="cube"),
                 Material("chrome", (0.85, 0.86, 0.88, 1), specular=0.9, shininess=0.9),
                 Material("steel", (0.6, 0.62, 0.65, 1), specular=0.7, shininess=0.7)]
    top = 2 * HH
    keypoints = [("tip", (HL + 0.131, 0, Z0)), ("ferrule_top", (HL + 0.007, 0, Z0 + 0.012)),
                 ("logo", (0.018, -0.013, top)), ("thumb_mark", (-0.032, 0.014, top)),
                 ("butt_end", (-HL - 0.009, -0.01, Z0 + 0.006))]
    return assemble("screwdriver", parts, materials, keypoints, "handle", paint)


def paint(obj: ObjectModel) -> dict:
    """Red handle with a yellow grip insert and ribs, a brand logo, a thumb mark; black butt with a hang hole."""
    handle = obj.part("handle")
    cvs = handle.face_canvases(RED)
    for i, cv in enumerate(cvs.values()):
        noise(cv, 31 + i, 0.05)

    def rd(cv, part, kp):
        return cv.to_rd(obj.part(part).local(obj.keypoint(kp)))

    top = cvs["+z"]
    rect(top, (-0.01, 0), (0.06, 0.03), YELLOW)
    stripes(top, 0.004, 0.35, (215, 160, 10), angle_deg=0, region=((-0.01, 0), (0.06, 0.03)))
    r, d = rd(top, "handle", "logo")
    circle(top, (r, d), 0.0075, BLACK)
    star(top, (r, d), 0.0062, YELLOW)
    text(top, "PH-2", (r + 0.022, d), 0.006, BLACK)
    r, d = rd(top, "handle", "thumb_mark")
    poly(top, [(r, d - 0.006), (r + 0.009, d), (r, d + 0.006)], BLACK)
    for f in ("+y", "-y"):
        stripes(cvs[f], 0.005, 0.4, (150, 25, 20), angle_deg=90)
        text(cvs[f], "ANYOKP" if f == "+y" else "6x150", (0.0, 0.0), 0.008, YELLOW)
    butt = obj.part("butt").face_canvases(BLACK)
    end = butt["-x"]
    r, d = rd(end, "butt", "butt_end")
    circle(end, (r, d), 0.006, (90, 90, 95))
    circle(end, (r, d), 0.0035, (5, 5, 5))
    rect(end, (-r, -d), (0.008, 0.004), RED)
    return {"handle": cube_face_images(cvs, 256), "butt": cube_face_images(butt, 128)}
