"""FaceLBS from the command line: import a face and a marker track, build clusters, bake, save, render.

With the bpy module (a venv of this repository):

    python scripts/facelbs.py --mesh face.obj --track take.c3d --out result.blend --render out.mp4

Inside Blender (the arguments after ``--``):

    blender -b scene.blend --python scripts/facelbs.py -- --mesh Face --track take.c3d --out result.blend

--mesh is a mesh file (OBJ, FBX, glTF/GLB, PLY, STL), imported with Blender's own importer, or the name
of a mesh object in the opened .blend (``blender -b FILE`` or ``--blend FILE``). Without an opened
.blend the scene starts empty. Progress goes to stdout as ``[facelbs] step: ...`` lines.

While --render runs, Blender's own output (its per-frame ``Fra:``, ``Saved:``, ``Video append frame``
and ``Time:`` lines on stdout, the headless ``EGL Error`` lines on stderr) is held back and the CLI
reports the frames done out of the total, the time elapsed and the time left itself, as
``[facelbs] render: ...`` lines (every 10 % or 2 s, and once at the end). --verbose lets Blender's
lines through. Should the render fail, Blender's last lines go to stderr before the error.

Exit codes: 0 done; 1 bad input (one line ``facelbs: error: ...`` on stderr saying what and where);
2 internal error (``facelbs: internal error: ...`` and a traceback on stderr), a failed render included.

Inside Blender the installed FaceLBS extension is used when it is enabled, else this repository's
``addon`` package (registered for the run and unregistered before exit).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROG = "facelbs"

MESH_IMPORTERS = {
    ".obj": ("wm", "obj_import"),
    ".fbx": ("import_scene", "fbx"),
    ".gltf": ("import_scene", "gltf"),
    ".glb": ("import_scene", "gltf"),
    ".ply": ("wm", "ply_import"),
    ".stl": ("wm", "stl_import"),
}
# Container per movie extension; H.264 in each.
VIDEO_FORMATS = {".mp4": "MPEG4", ".mkv": "MKV", ".mov": "QUICKTIME"}
IMAGE_FORMATS = {".png": "PNG"}
# First identifier the running Blender knows wins (Eevee is BLENDER_EEVEE_NEXT in 4.2-4.5).
ENGINES = {
    "workbench": ("BLENDER_WORKBENCH",),
    "eevee": ("BLENDER_EEVEE_NEXT", "BLENDER_EEVEE"),
    "cycles": ("CYCLES",),
}
DEFAULT_RESOLUTION = (480, 480)


class UsageError(Exception):
    """Bad input found by the CLI itself (arguments, files, object names): exit 1."""


class _Parser(argparse.ArgumentParser):
    # argparse prints usage and exits 2 on a bad argument; bad input here is exit 1, one line.
    def error(self, message):
        raise UsageError(message)


def _import_options_module():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module("addon.core.take.options")


def _flag(name) -> str:
    return "--" + name.replace("_", "-")


def add_import_options(ap):
    """A --flag for every import option that ImportOptions offers the command line (its one declaration):
    bools as --x / --no-x, choices in any case; left out, an option keeps the pipeline's default."""
    options = _import_options_module()
    group = ap.add_argument_group("import options (see the README's import options table)")
    for f, opt in options.option_fields():
        if not opt.cli:
            continue
        kind = type(f.default)
        text = f"{opt.description} (default {f.default!r})"
        if kind is bool:
            group.add_argument(_flag(f.name), dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                               help=text)  # fmt: skip
        elif opt.items:
            shown = "|".join(i[0] for i in opt.items) if len(opt.items) <= 8 else "NAME"
            group.add_argument(_flag(f.name), dest=f.name, type=str.upper, metavar=shown, help=text)
        else:
            group.add_argument(_flag(f.name), dest=f.name, type=kind, metavar=kind.__name__.upper(), help=text)


def import_options(args):
    """The ImportOptions the arguments ask for; a bad value is one error naming its flag."""
    options = _import_options_module()
    wanted = {f.name: getattr(args, f.name) for f, opt in options.option_fields() if opt.cli}
    wanted = {k: v for k, v in wanted.items() if v is not None}
    if isinstance(args.neutral_value, tuple):
        wanted["neutral_frame"], wanted["neutral_frame_end"] = args.neutral_value
    else:
        wanted["neutral_frame"] = args.neutral_value
    if args.take_name:
        wanted["take_name"] = args.take_name
    FaceLBSError = importlib.import_module("addon.core.errors").FaceLBSError
    for name, value in wanted.items():
        try:
            options.ImportOptions.from_kwargs(**{name: value})
        except FaceLBSError as err:
            flag = "--neutral" if name.startswith("neutral_frame") else _flag(name)
            raise UsageError(f"{flag}: {_one_line(err)}") from None
    try:
        return options.ImportOptions.from_kwargs(**wanted)
    except FaceLBSError as err:
        raise UsageError(f"options: {_one_line(err)}") from None


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog=PROG, description=__doc__.split("\n\n")[0], epilog="Exit codes: 0 done, 1 bad input, 2 internal error."
    )
    ap.add_argument(
        "--mesh",
        required=True,
        help="the face: a mesh file (.obj .fbx .gltf .glb .ply .stl) or a mesh object's name in the opened .blend",
    )
    ap.add_argument(
        "--track",
        required=True,
        nargs="+",
        metavar="TRACK",
        help="the marker track (C3D, TRC, Motive CSV, generic CSV); several files, a folder of them or a quoted "
        "glob make one take each, on the same face and clusters",
    )
    ap.add_argument("--blend", metavar="FILE.blend", help="open this .blend first (what `blender -b FILE.blend` does)")
    ap.add_argument(
        "--neutral",
        default="0",
        metavar="N",
        help="the rest pose: sample index from 0 (after the frame range and resampling), "
        "or a range A-B where the pipeline accepts one (default 0)",
    )
    ap.add_argument("--method", default=None, help="clustering method: GEODESIC (default) or EUCLIDEAN (the paper's)")
    ap.add_argument(
        "--falloff", default=None, help="cluster weights: SMOOTH (default), SHEPARD, LINEAR or PAPER_AXIS (the paper's)"
    )
    ap.add_argument("--mask-group", default="", metavar="GROUP", help="only this vertex group's vertices are clustered")
    ap.add_argument("--take-name", metavar="NAME", help="name of the take (and its action FaceLBS.NAME)")
    ap.add_argument(
        "--keep-clusters",
        action="store_true",
        help="bake on the clusters the face has (painted weights of the --blend), built only for a take whose "
        "markers have none",
    )
    add_import_options(ap)
    ap.add_argument(
        "--no-reduce",
        dest="reduce_keys",
        action="store_false",
        default=None,
        help="one key per sample on the marker and shape-key curves (the same as --no-reduce-keys)",
    )
    ap.add_argument(
        "--solve-shapes",
        nargs="?",
        const="",
        default=None,
        metavar="KEYS",
        help="instead of the LBS bake, key the face's own shape keys (all the markers can see, or 'a, b, c')",
    )
    ap.add_argument(
        "--residual",
        default="NONE",
        type=str.upper,
        choices=("NONE", "LBS"),
        help="with --solve-shapes: LBS bakes what the shape keys cannot explain on top (default NONE)",
    )
    ap.add_argument(
        "--curvature",
        default=None,
        type=_curvature,
        metavar="AUTO|N",
        help="with --solve-shapes: the penalty on the weights' bending (default AUTO: from the take's noise)",
    )
    ap.add_argument(
        "--out", metavar="RESULT.blend", help="save the baked scene here (several takes: each as soon as it is done)"
    )
    ap.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="with several takes: N Blender processes at once, one take each (merged into --out in take order)",
    )
    ap.add_argument(
        "--out-dir",
        metavar="DIR",
        help="instead of --out: one DIR/<take>.blend per take, each from the scene as it was before the first",
    )
    ap.add_argument(
        "--compress",
        action="store_true",
        help="save --out compressed (Blender's own compression: any Blender opens it, a few times smaller)",
    )
    ap.add_argument(
        "--render",
        metavar="OUT",
        help="render the frame range: a movie (.mp4 .mkv .mov, H.264) or a PNG sequence (frames/####.png)",
    )
    ap.add_argument(
        "--frames",
        metavar="A-B",
        help="the scene's frame range for rendering (and in --out); default: the take's "
        "frames in a new scene, the .blend's range otherwise",
    )
    ap.add_argument(
        "--engine",
        default="workbench",
        choices=("workbench", "eevee", "cycles", "scene"),
        help="render engine (default workbench; 'scene' keeps the .blend's)",
    )
    ap.add_argument(
        "--resolution",
        metavar="WxH",
        help=f"render size (default {DEFAULT_RESOLUTION[0]}x{DEFAULT_RESOLUTION[1]} in a new "
        "scene, the .blend's otherwise)",
    )
    ap.add_argument(
        "--verbose",
        action="store_true",
        help="let Blender's own output through while rendering (its per-frame Fra:, Saved:, "
        "Video append frame lines and warnings); by default they are held back and the "
        "CLI reports frames done, time elapsed and time left",
    )
    return ap


def in_blender() -> bool:
    """True inside a Blender executable (``blender --python``), False with the bpy module."""
    bpy = sys.modules.get("bpy")
    # Blender imports bpy before it runs the script; the module has no executable.
    return bpy is not None and bool(bpy.app.binary_path)


def script_args(argv=None) -> list:
    """The CLI's own arguments: after '--' if present, else sys.argv[1:] (the bpy module) or none."""
    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        return argv[argv.index("--") + 1 :]
    # Inside Blender everything on the command line is Blender's own.
    return [] if in_blender() else argv[1:]


def parse_frames(text, what="--frames"):
    """'A-B' (or 'A') -> (A, B), whole frames, A <= B."""
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:[-:]\s*(-?\d+)\s*)?", str(text))
    if not m:
        raise UsageError(f"{what}: expected a frame range like 1-120, got {text!r}")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) is not None else a
    if b < a:
        raise UsageError(f"{what}: the range {text!r} ends before it starts")
    return a, b


def parse_neutral(text):
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return parse_frames(text, "--neutral")
    except UsageError:
        raise UsageError(f"--neutral: expected a sample index (0, 1, ...) or a range A-B, got {text!r}") from None


def parse_resolution(text):
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or not (4 <= int(m.group(1)) <= 65536 and 4 <= int(m.group(2)) <= 65536):
        raise UsageError(f"--resolution: expected WIDTHxHEIGHT like 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _curvature(text):
    """--curvature: None for AUTO, else a number >= 0."""
    if str(text).strip().upper() == "AUTO":
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected AUTO or a number >= 0, got {text!r}")
    return value


def _existing_file(path, what) -> str:
    p = os.path.abspath(os.path.expanduser(path))
    if not os.path.exists(p):
        raise UsageError(f"{what}: {p}: no such file")
    if not os.path.isfile(p):
        raise UsageError(f"{what}: {p}: not a file")
    return p


def expand_tracks(args) -> tuple:
    """(the capture files of --track, their take names): one given file keeps --take-name or the import's
    own name; several are named after their files."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    files = importlib.import_module("addon.core.take.files")
    FaceLBSError = importlib.import_module("addon.core.errors").FaceLBSError
    try:
        tracks = files.expand_tracks(args.track)
    except FaceLBSError as err:
        raise UsageError(f"--track: {_one_line(err)}") from None
    if args.take_name and len(tracks) > 1:
        raise UsageError(f"--take-name: names one take; {len(tracks)} tracks were given (each is named after its file)")
    return tracks, [args.take_name] if len(tracks) == 1 else files.take_names(tracks)


def check_args(args):
    """Everything about the arguments that needs no Blender: fail before the slow work starts."""
    args.neutral_value = parse_neutral(args.neutral)
    args.frame_range = parse_frames(args.frames) if args.frames else None
    args.size = parse_resolution(args.resolution) if args.resolution else None
    args.tracks, args.take_names = expand_tracks(args)
    if args.blend:
        args.blend = _existing_file(args.blend, "--blend")
    args.mesh_file = None
    if os.path.isfile(args.mesh) or os.path.splitext(args.mesh)[1].lower() in MESH_IMPORTERS or os.sep in args.mesh:
        args.mesh_file = _existing_file(args.mesh, "--mesh")
        if os.path.splitext(args.mesh_file)[1].lower() not in MESH_IMPORTERS:
            raise UsageError(
                f"--mesh: {args.mesh_file}: not a mesh file Blender imports here "
                f"({', '.join(MESH_IMPORTERS)}); or give a mesh object's name"
            )
    if args.jobs < 1:
        raise UsageError(f"--jobs: expected 1 or more processes, got {args.jobs}")
    if args.out and args.out_dir:
        raise UsageError("--out and --out-dir: give one (all takes in one .blend, or one .blend per take)")
    if args.out:
        args.out = os.path.abspath(os.path.expanduser(args.out))
        if not args.out.lower().endswith(".blend"):
            raise UsageError(f"--out: {args.out}: the result is a .blend file")
    if args.out_dir:
        args.out_dir = os.path.abspath(os.path.expanduser(args.out_dir))
        if os.path.exists(args.out_dir) and not os.path.isdir(args.out_dir):
            raise UsageError(f"--out-dir: {args.out_dir}: not a folder")
    if args.render and len(args.tracks) > 1:
        raise UsageError(f"--render: renders one take; {len(args.tracks)} were given (see the README's 'Render farm')")
    if args.render:
        args.render = os.path.abspath(os.path.expanduser(args.render))
        ext = os.path.splitext(args.render)[1].lower()
        if ext not in VIDEO_FORMATS and ext not in IMAGE_FORMATS:
            raise UsageError(
                f"--render: {args.render}: expected a movie ({', '.join(VIDEO_FORMATS)}) or "
                f"a PNG sequence like frames/####.png"
            )
    args.method = args.method.upper() if args.method else None
    args.falloff = args.falloff.upper() if args.falloff else None
    args.options = import_options(args)
    return args


# ---------------------------------------------------------------- the add-on


class Addon:
    """The FaceLBS package in use: its pipeline module and error type."""

    def __init__(self, package, registered_here):
        self.package = package
        self.pipeline = importlib.import_module(package + ".blender.pipeline")
        self.FaceLBSError = importlib.import_module(package + ".core.errors").FaceLBSError
        self.registered_here = registered_here

    def unregister(self):
        if self.registered_here:
            importlib.import_module(self.package).unregister()
            self.registered_here = False


def load_addon():
    """The installed extension if Blender has it enabled, else this repository's copy (registered)."""
    import bpy

    if in_blender():
        for name in bpy.context.preferences.addons.keys():
            if name.rsplit(".", 1)[-1] == "facelbs":
                try:
                    return Addon(name, registered_here=False)
                except ImportError:
                    break
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    addon = importlib.import_module("addon")
    if hasattr(bpy.types, "FACELBS_OT_bake"):
        return Addon("addon", registered_here=False)
    addon.register()
    return Addon("addon", registered_here=True)


# ---------------------------------------------------------------- scene helpers (the demo uses these too)


class Log:
    def __init__(self, stream=None):
        self.t0 = time.perf_counter()
        self.stream = stream

    def __call__(self, step, msg):
        print(f"[{PROG}] {step}: {msg}", file=self.stream or sys.stdout, flush=True)

    def elapsed(self):
        return time.perf_counter() - self.t0


def import_mesh(path, log=None):
    """Import a mesh file with Blender's importer; the face is the new mesh object with most vertices."""
    import bpy

    ext = os.path.splitext(path)[1].lower()
    mod, name = MESH_IMPORTERS[ext]
    op = getattr(getattr(bpy.ops, mod), name)
    before = set(bpy.data.objects)
    try:
        result = op(filepath=path)
    except RuntimeError as err:
        raise UsageError(
            f"--mesh: {os.path.basename(path)}: Blender's importer failed: {_one_line(str(err))}"
        ) from None
    meshes = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if "FINISHED" not in result or not meshes:
        raise UsageError(f"--mesh: {os.path.basename(path)}: no mesh in the file")
    meshes.sort(key=lambda o: (-len(o.data.vertices), o.name))
    face = meshes[0]
    if len(face.data.vertices) == 0:
        raise UsageError(f"--mesh: {os.path.basename(path)}: the mesh has no vertices")
    if log is not None:
        extra = f" (the largest of {len(meshes)} meshes)" if len(meshes) > 1 else ""
        log("mesh", f"{face.name!r} from {os.path.basename(path)}: {len(face.data.vertices):,} vertices{extra}")
    return face


def find_mesh_object(name, log=None):
    import bpy

    ob = bpy.data.objects.get(name)
    where = os.path.basename(bpy.data.filepath) or "the scene"
    if ob is None:
        meshes = sorted(o.name for o in bpy.data.objects if o.type == "MESH")
        listed = ", ".join(repr(n) for n in meshes[:8]) + (" ..." if len(meshes) > 8 else "")
        raise UsageError(
            f"--mesh: no object named {name!r} in {where}"
            + (f" (mesh objects: {listed})" if meshes else " (it has no mesh objects)")
        )
    if ob.type != "MESH":
        raise UsageError(f"--mesh: {name!r} in {where} is a {ob.type.lower()} object, not a mesh")
    if log is not None:
        log("mesh", f"{ob.name!r} in {where}: {len(ob.data.vertices):,} vertices")
    return ob


def world_bounds(ob):
    """(min, max) corners of the object's evaluated bounding box in world space, as mathutils Vectors."""
    from mathutils import Vector

    pts = [ob.matrix_world @ Vector(c) for c in ob.bound_box]
    lo = Vector([min(p[i] for p in pts) for i in range(3)])
    hi = Vector([max(p[i] for p in pts) for i in range(3)])
    return lo, hi


def add_front_camera(scene, ob, *, lens=50.0, margin=1.2, name="Camera"):
    """A camera in front of the face (Blender's front view: the face looks along -Y) framing it.

    The bounding box's width and height, with ``margin``, fill the render's field of view
    at its aspect ratio in the box's middle depth plane.
    """
    import bpy

    lo, hi = world_bounds(ob)
    centre = (lo + hi) / 2
    width, height = max(hi.x - lo.x, 1e-6), max(hi.z - lo.z, 1e-6)
    data = bpy.data.cameras.new(name)
    data.lens = lens
    data.sensor_fit = "AUTO"
    r = scene.render
    rx, ry = r.resolution_x * r.pixel_aspect_x, r.resolution_y * r.pixel_aspect_y
    # AUTO fit: the sensor width spans the larger image side.
    t = 0.5 * data.sensor_width / lens
    tan_h, tan_v = (t, t * ry / rx) if rx >= ry else (t * rx / ry, t)
    dist = max(0.5 * width * margin / tan_h, 0.5 * height * margin / tan_v)
    data.clip_start = max(1e-3, 0.01 * dist)
    data.clip_end = 100.0 * dist + (hi.y - lo.y)
    cam = bpy.data.objects.new(name, data)
    scene.collection.objects.link(cam)
    cam.location = (centre.x, centre.y - dist, centre.z)
    cam.rotation_euler = (math.radians(90.0), 0.0, 0.0)
    scene.camera = cam
    return cam


def ensure_camera(scene, ob, log=None):
    if scene.camera is not None:
        return scene.camera
    cams = [o for o in scene.objects if o.type == "CAMERA"]
    if cams:
        scene.camera = cams[0]
        if log is not None:
            log("render", f"using camera {cams[0].name!r}")
        return cams[0]
    cam = add_front_camera(scene, ob)
    if log is not None:
        log("render", f"no camera in the scene: added {cam.name!r} in front of {ob.name!r}")
    return cam


def set_engine(scene, engine):
    if engine == "scene":
        return scene.render.engine
    for ident in ENGINES[engine]:
        try:
            scene.render.engine = ident
            return ident
        except TypeError:
            continue
    raise UsageError(f"--engine: this Blender has no {engine} engine")


def set_output_format(scene, path):
    """Image settings for ``path``: FFMPEG H.264 for movies, PNG for image sequences."""
    r = scene.render
    ims = r.image_settings
    ext = os.path.splitext(path)[1].lower()
    video = ext in VIDEO_FORMATS
    # Blender 5.0 splits image and movie formats: the media type comes first.
    if hasattr(ims, "media_type"):
        ims.media_type = "VIDEO" if video else "IMAGE"
    if video:
        ims.file_format = "FFMPEG"
        r.ffmpeg.format = VIDEO_FORMATS[ext]
        r.ffmpeg.codec = "H264"
        r.ffmpeg.constant_rate_factor = "MEDIUM"
        r.ffmpeg.ffmpeg_preset = "GOOD"
        r.ffmpeg.audio_codec = "NONE"
        r.use_file_extension = True
        return path
    ims.file_format = IMAGE_FORMATS[ext]
    ims.color_mode = "RGBA"
    r.use_file_extension = True
    head, tail = os.path.split(path)
    if "#" not in tail:
        # Blender puts the frame number where the #s are; without any it appends them after the name.
        stem, e = os.path.splitext(tail)
        tail = f"{stem}{'_' if stem else ''}####{e}"
    return os.path.join(head, tail)


def setup_render(scene, path, *, engine="workbench", size=None):
    """Engine, size, format and output path for rendering to ``path`` (kept in a saved .blend)."""
    r = scene.render
    set_engine(scene, engine)
    if size is not None:
        r.resolution_x, r.resolution_y = size
        r.resolution_percentage = 100
    if os.path.splitext(path)[1].lower() in VIDEO_FORMATS:
        # H.264 wants even dimensions.
        r.resolution_x += r.resolution_x % 2
        r.resolution_y += r.resolution_y % 2
    r.filepath = set_output_format(scene, path)
    return r.filepath


class RenderError(RuntimeError):
    """The render failed or left out frames (an exit 2: not the arguments' fault)."""


def _flush_c_stdio():
    """Flush the C library's stdio buffers, where Blender's printf output waits while fd 1 is a pipe."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, TypeError, AttributeError):
        # No C library to reach (Windows): Blender flushes its own lines there.
        pass


class HiddenOutput:
    """Blender's output hidden while in the block: fds 1 and 2 go to a temporary file.

    Python's sys.stdout / sys.stderr go there too (Blender prints its operator reports through
    them); ``shown()`` points them back at the real fds for the CLI's own lines. After the block
    ``last_lines`` holds the file's last lines (without the headless EGL chatter).
    """

    FDS = (1, 2)

    def __init__(self, keep=12):
        self.keep = keep
        self.last_lines = []
        self._saved = {}
        self._real = {}
        self._sink = None

    def __enter__(self):
        self._flush_all()
        try:
            self._sink = tempfile.TemporaryFile(prefix="facelbs-render-")
            for fd in self.FDS:
                self._saved[fd] = os.dup(fd)
        except OSError:
            # No fd 1 or 2 to hide (a detached process): render with Blender's output as it is.
            self._close_saved()
            return self
        for name, fd in (("stdout", 1), ("stderr", 2)):
            stream = getattr(sys, name)
            try:
                writes_to_fd = stream is not None and stream.fileno() == fd
            except (AttributeError, OSError, ValueError):
                writes_to_fd = False
            if writes_to_fd:
                self._real[name] = open(
                    self._saved[fd],
                    "w",
                    buffering=1,
                    closefd=False,
                    encoding=getattr(stream, "encoding", None) or "utf-8",
                    errors="backslashreplace",
                )
        for fd in self.FDS:
            os.dup2(self._sink.fileno(), fd)
        return self

    @contextlib.contextmanager
    def shown(self):
        """sys.stdout / sys.stderr on the real fds for the block (the CLI's own lines)."""
        hidden = {name: getattr(sys, name) for name in self._real}
        for name, real in self._real.items():
            setattr(sys, name, real)
        try:
            yield
        finally:
            for name, stream in hidden.items():
                with contextlib.suppress(Exception):
                    getattr(sys, name).flush()
                setattr(sys, name, stream)

    def __exit__(self, *exc):
        self._flush_all()
        for real in self._real.values():
            with contextlib.suppress(Exception):
                real.close()
        self._real = {}
        for fd, saved in self._saved.items():
            os.dup2(saved, fd)
        self._close_saved()
        if self._sink is not None:
            self.last_lines = self._tail()
            self._sink.close()
            self._sink = None
        return False

    @staticmethod
    def _flush_all():
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        _flush_c_stdio()

    def _close_saved(self):
        for saved in self._saved.values():
            os.close(saved)
        self._saved = {}

    def _tail(self):
        f = self._sink
        size = f.seek(0, os.SEEK_END)
        f.seek(max(0, size - 16384))
        lines = f.read().decode("utf-8", "replace").splitlines()
        lines = [ln.rstrip() for ln in lines if ln.strip() and not ln.startswith("EGL Error")]
        return lines[-self.keep :]


def _duration(seconds) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


class RenderProgress:
    """Frames written out of ``total``, logged at each further 10 % or ``every`` seconds since the last line.

    The last frame logs nothing: the caller's final line reports the whole render.
    """

    def __init__(self, total, log, every=2.0):
        self.total = max(1, int(total))
        self.log = log
        self.every = every
        self.done = 0
        self.t0 = self.last_t = time.perf_counter()
        self.last_step = 0

    def elapsed(self):
        return time.perf_counter() - self.t0

    def frame_written(self, *_args):
        # A Blender handler: an exception here would only be printed (into the hidden output).
        self.done += 1
        if self.log is None or self.done >= self.total:
            return
        now = time.perf_counter()
        step = 10 * self.done // self.total
        if step <= self.last_step and now - self.last_t < self.every:
            return
        self.last_step, self.last_t = step, now
        spent = now - self.t0
        left = spent / self.done * (self.total - self.done)
        self.log(
            "render",
            f"{self.done}/{self.total} frames ({100 * self.done // self.total}%), "
            f"{_duration(spent)} elapsed, about {_duration(left)} left",
        )


def render_animation(scene, path, *, engine="workbench", size=None, log=None, verbose=False):
    """Render the scene's frame range to a movie or PNG sequence; returns the written file(s).

    Blender's own output is held back unless ``verbose``; ``log`` gets the progress. A failed render
    prints Blender's last lines on stderr and raises RenderError.
    """
    import bpy

    r = scene.render
    out_dir = os.path.dirname(path) or "."
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--render: cannot create the folder {out_dir}: {err.strerror or err}") from None
    setup_render(scene, path, engine=engine, size=size)
    frames = range(scene.frame_start, scene.frame_end + 1, max(1, scene.frame_step))
    n = len(frames)
    if log is not None:
        w = r.resolution_x * r.resolution_percentage // 100
        h = r.resolution_y * r.resolution_percentage // 100
        step = f", every {scene.frame_step}" if scene.frame_step > 1 else ""
        log("render", f"{n} frames ({scene.frame_start}-{scene.frame_end}{step}) at {w}x{h}, {r.engine} -> {path}")
    hidden = None if verbose else HiddenOutput()

    def show(step, msg):
        with hidden.shown() if hidden is not None else contextlib.nullcontext():
            log(step, msg)

    progress = RenderProgress(n, show if log is not None else None)
    handlers = bpy.app.handlers.render_write
    handlers.append(progress.frame_written)
    failure = None
    try:
        with hidden if hidden is not None else contextlib.nullcontext():
            bpy.ops.render.render(animation=True, scene=scene.name)
    except RuntimeError as err:
        failure = err
    finally:
        # A handler left behind would fire in later renders (and bpy 4.5 hangs at exit with one).
        while progress.frame_written in handlers:
            handlers.remove(progress.frame_written)
    if os.path.splitext(path)[1].lower() in VIDEO_FORMATS:
        files = [r.frame_path(frame=scene.frame_start)]
    else:
        files = [r.frame_path(frame=f) for f in frames]
    missing = [f for f in files if not os.path.isfile(f)]
    if failure is not None or missing:
        # Blender's operator report repeats the error itself: only the lines before it add anything.
        lines = [
            ln
            for ln in (hidden.last_lines if hidden is not None else [])
            if failure is None or _one_line(ln) != _one_line(failure)
        ]
        if lines:
            print(
                "Blender's last lines before the render failed:\n" + "\n".join("    " + ln for ln in lines),
                file=sys.stderr,
                flush=True,
            )
        where = f"after {progress.done} of {n} frames"
        if failure is not None:
            raise RenderError(f"the render stopped {where}: {_one_line(failure)}") from failure
        raise RenderError(f"the render ({where}) wrote no {missing[0]}")
    if log is not None:
        spent = progress.elapsed()
        of = f"{progress.done} of {n}" if progress.done != n else f"{n}"
        log(
            "render",
            f"rendered {of} frame{'s' if n != 1 else ''} in {_duration(spent)} "
            f"({spent / max(1, progress.done):.2f} s a frame)",
        )
        log("render", f"wrote {files[0]}" + (f" ... {files[-1]}" if len(files) > 1 else ""))
    return files


def _one_line(text) -> str:
    return " ".join(str(text).split())


# ---------------------------------------------------------------- the pipeline


def run_pipeline(
    api, ob, track_path, *, options=None, neutral=None, method=None, falloff=None, mask_group="",
    scene=None, log=None, solve=None, residual="NONE", curvature=None, build=True, **import_kwargs,
):  # fmt: skip
    """import_track -> build_clusters -> bake on ``ob`` (or solve_shapes with ``solve``: '' for every key
    the markers see, or 'a, b'; ``residual`` 'NONE' or 'LBS'; ``curvature`` None: from the noise).

    options: an ImportOptions, and/or its options as keywords; neutral: a sample index or an (A, B)
    range (neutral_frame, neutral_frame_end). None means the pipeline's default. build=False keeps the
    face's clusters where every marker of the take has its groups (a later take of a batch shares the
    first one's); a take with other markers gets clusters of its own.
    """
    import bpy

    log = log or (lambda step, msg: None)
    pl = api.pipeline
    scene = scene if scene is not None else bpy.context.scene
    kw = {k: v for k, v in import_kwargs.items() if v is not None}
    if isinstance(neutral, tuple):
        kw["neutral_frame"], kw["neutral_frame_end"] = neutral
    elif neutral is not None:
        kw["neutral_frame"] = neutral
    opts = options.as_dict() if options is not None else {}
    opts.update(kw)

    def step(what, func, *a, **kw):
        # Bad input keeps the pipeline's own words (file, line, column, marker), led by the step.
        try:
            return func(*a, **kw)
        except api.FaceLBSError as err:
            raise UsageError(f"{what}: {_one_line(err)}") from None

    t = time.perf_counter()
    res = step("import", pl.import_track, ob, track_path, scene=scene, **opts)
    log("import", f"{_one_line(res.message)} ({time.perf_counter() - t:.1f} s)")
    for w in res.warnings:
        log("warning", _one_line(w))
    log("take", ob.facelbs.take)

    if build or not pl.has_clusters(ob):
        t = time.perf_counter()
        chosen = {k: v for k, v in (("method", method), ("falloff", falloff)) if v}  # else the pipeline's
        res = step("build clusters", pl.build_clusters, ob, mask_group=mask_group, **chosen)
        log("clusters", f"{_one_line(res.message)} ({time.perf_counter() - t:.1f} s)")
        for w in res.warnings:
            log("warning", _one_line(w))

    t = time.perf_counter()
    if solve is not None:
        res = step("solve shapes", pl.solve_shapes, ob, keys=solve, residual=residual, curvature=curvature,
                   scene=scene)  # fmt: skip
        log("solve", f"{_one_line(res.message)} ({time.perf_counter() - t:.1f} s)")
    else:
        res = step("bake", pl.bake, ob, scene=scene)
        log("bake", f"{_one_line(res.message)} ({time.perf_counter() - t:.1f} s)")
    for w in res.warnings:
        log("warning", _one_line(w))
    return res


def open_face(args, log, reopen=False):
    """(the face, the scene): the --blend (or an empty scene) opened again if ``reopen``, the face imported
    or found there and made active."""
    import bpy

    if reopen:
        if args.blend:
            bpy.ops.wm.open_mainfile(filepath=args.blend)
        else:
            bpy.ops.wm.read_homefile(use_empty=True)
    if bpy.context.mode != "OBJECT" and bpy.ops.object.mode_set.poll():
        bpy.ops.object.mode_set(mode="OBJECT")
    ob = import_mesh(args.mesh_file, log) if args.mesh_file else find_mesh_object(args.mesh, log)
    vl = bpy.context.view_layer
    if ob.name in vl.objects:
        vl.objects.active = ob
        ob.select_set(True)
    return ob, bpy.context.scene


class Counted:
    """A log that also counts the warnings it is given."""

    def __init__(self, log):
        self.log, self.warnings = log, 0

    def __call__(self, step, msg):
        self.warnings += step == "warning"
        self.log(step, msg)


def bake_take(api, args, ob, scene, track, name, log, build, fresh, span):
    """One take through the pipeline, the scene's frame range set (span: the frames of the takes so far,
    widened by this one), the render set up; (frames, markers, warnings)."""
    counted = Counted(log)
    run_pipeline(api, ob, track, options=args.options, method=args.method, falloff=args.falloff,
                 mask_group=args.mask_group, scene=scene, log=counted, solve=args.solve_shapes,
                 residual=args.residual, curvature=args.curvature, build=build, take_name=name)  # fmt: skip
    s = ob.facelbs
    span[0], span[1] = min(span[0], s.bake_frame_start), max(span[1], s.bake_frame_end)
    if args.frame_range is not None:
        scene.frame_start, scene.frame_end = args.frame_range
    elif fresh:
        scene.frame_start, scene.frame_end = int(math.floor(span[0])), int(math.ceil(span[1]))
    if args.render:
        ensure_camera(scene, ob, log)
        if args.size is None and fresh:
            args.size = DEFAULT_RESOLUTION
        # Before saving: `blender -b result.blend -a` then renders the same.
        setup_render(scene, args.render, engine=args.engine, size=args.size)
    frames = int(round(s.bake_frame_end - s.bake_frame_start)) + 1
    return frames, len(s.markers), counted.warnings


def save_blend(args, scene, path, log) -> None:
    import bpy

    os.makedirs(os.path.dirname(path), exist_ok=True)
    try:
        bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False, compress=args.compress)
    except RuntimeError as err:
        raise UsageError(f"--out: {path}: cannot save: {_one_line(err)}") from None
    log("save", f"{path} (frames {scene.frame_start}-{scene.frame_end}; plays without the add-on)")


def drop_failed_take(api, ob, name) -> None:
    """What a take that failed half-way made (its action), so the saved file holds finished takes only."""
    try:
        if name and api.pipeline.find_take(ob, name) >= 0:
            api.pipeline.remove_take(ob, name)
    except (api.FaceLBSError, ReferenceError):
        pass


def summary_table(rows) -> str:
    """The batch's summary: take, frames, markers, warnings, seconds, result; one line each."""
    head = ("take", "frames", "markers", "warnings", "seconds", "result")
    body = [(r["take"], str(r.get("frames", "-")), str(r.get("markers", "-")), str(r.get("warnings", "-")),
             f"{r['seconds']:.1f}", r["result"]) for r in rows]  # fmt: skip
    widths = [max(len(row[i]) for row in [head, *body]) for i in range(len(head) - 1)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row[:-1], widths)) + "  " + row[-1] for row in [head, *body]]
    return "\n".join(lines)


def run_takes(api, args, log, fresh) -> int:
    """Every take of --track onto the face: in the one scene (--out, clusters shared, saved after each take)
    or each in the scene as it was (--out-dir). A take that fails is one line and the others go on;
    exit 1 if any failed."""
    rows, built, span = [], args.keep_clusters, [math.inf, -math.inf]
    ob, scene = open_face(args, log)
    many = len(args.tracks) > 1
    for k, (track, name) in enumerate(zip(args.tracks, args.take_names)):
        t0 = time.perf_counter()
        try:
            if args.out_dir and k:
                ob, scene = open_face(args, log, reopen=True)
                built, span = args.keep_clusters, [math.inf, -math.inf]
            row = bake_here(api, args, ob, scene, k, track, name, log, not built, fresh, span, many=many)
        except KeyboardInterrupt:
            rows.append({"k": k, "take": name or track, "seconds": time.perf_counter() - t0, "result": "interrupted"})
            print(f"{PROG}: interrupted: the takes done are saved", file=sys.stderr, flush=True)
            log("summary", "\n" + summary_table(rows))
            return 130
        built = built or row["result"] == "ok"
        rows.append(row)
    if args.render:
        render_animation(scene, args.render, engine=args.engine, size=args.size, log=log, verbose=args.verbose)
    if many:
        log("summary", f"{sum(r['result'] == 'ok' for r in rows)} of {len(rows)} takes\n" + summary_table(rows))
    return 1 if any(r["result"] != "ok" for r in rows) else 0


def take_failed(name, track, reason) -> str:
    """One line on stderr for a take that failed (take, file, why); its summary result."""
    print(f"{PROG}: error: take {name}: {track}: {_one_line(reason)}", file=sys.stderr, flush=True)
    return f"failed: {_one_line(reason)}"


# ---------------------------------------------------------------- takes in worker processes

# The CLI's own flags a worker is given anew (value count; -1: all values up to the next flag).
_WORKER_FLAGS = {"--track": -1, "--out": 1, "--out-dir": 1, "--jobs": 1, "--take-name": 1, "--keep-clusters": 0}


def worker_argv(argv, own, drop=()) -> list:
    """A worker's command line: this CLI on one take (``own``: its flags), with every other flag of
    ``argv`` as given, the flags in ``drop`` left out too."""
    skip = {**_WORKER_FLAGS, **{f: 1 for f in drop}}
    rest, i = [], 0
    while i < len(argv):
        flag = argv[i].split("=", 1)[0]
        if flag in skip:
            n = skip[flag]
            i += 1
            if "=" in argv[i - 1]:
                continue
            while n and i < len(argv) and not (argv[i].startswith("--") and len(argv[i]) > 2):
                i, n = i + 1, n - 1
            continue
        rest.append(argv[i])
        i += 1
    cli = os.path.abspath(__file__)
    if in_blender():
        import bpy

        return [bpy.app.binary_path, "-b", "--python", cli, "--", *own, *rest]
    return [sys.executable, cli, *own, *rest]


def _worker_result(proc, out, err) -> tuple:
    """(warnings, reason or '') of a finished worker from its output."""
    warnings = sum(ln.startswith(f"[{PROG}] warning:") for ln in out.splitlines())
    if proc.returncode == 0:
        return warnings, ""
    lines = [ln for ln in err.splitlines() if ln.startswith(f"{PROG}: ")]
    reason = lines[0].split(": ", 1)[1] if lines else f"exit {proc.returncode}"
    return warnings, reason.removeprefix("error: ")


class Workers:
    """Worker processes of the batch, each on one take: start, and collect the finished ones."""

    def __init__(self):
        self.running = {}

    def start(self, k, argv) -> None:
        files = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
        self.running[k] = (subprocess.Popen(argv, stdout=files[0], stderr=files[1], text=True), files)

    def finished(self) -> list:
        """[(k, warnings, reason)] of the workers done since the last call."""
        out = []
        for k, (proc, files) in list(self.running.items()):
            if proc.poll() is not None:
                text, err = (f.seek(0) or f.read() for f in files)
                out.append((k, *_worker_result(proc, text, err)))
                del self.running[k]
        return out

    def stop(self) -> None:
        for proc, _files in self.running.values():
            proc.kill()


def _first_take(api, args, log, fresh, tracks, rows):
    """(face, scene, span): takes baked here until one lands (the clusters are built on it); the ones that
    fail are rows."""
    ob, scene = open_face(args, log)
    span = [math.inf, -math.inf]
    while tracks:
        k, track, name = tracks.pop(0)
        row = bake_here(api, args, ob, scene, k, track, name, log, not args.keep_clusters, fresh, span)
        rows.append(row)
        if row["result"] == "ok":
            break
    return ob, scene, span


def bake_here(api, args, ob, scene, k, track, name, log, build, fresh, span, many=True) -> dict:
    """One take in this process, saved (--out, or --out-dir's file for it); its summary row. With many takes
    a failure is one line on stderr and the row says so; with one it is raised."""
    t0 = time.perf_counter()
    row = {"k": k, "take": name or os.path.splitext(os.path.basename(track))[0]}
    if many:
        log("take", f"{k + 1}/{len(args.tracks)}: {track}")
    try:
        frames, markers, warnings = bake_take(api, args, ob, scene, track, name, log, build, fresh, span)
        row.update(take=ob.facelbs.take, frames=frames, markers=markers, warnings=warnings, result="ok")
        out = os.path.join(args.out_dir, f"{ob.facelbs.take}.blend") if args.out_dir else args.out
        if out:
            save_blend(args, scene, out, log)
    except (UsageError, api.FaceLBSError) as err:
        if not many:
            raise
        row["result"] = take_failed(row["take"], track, err)
        drop_failed_take(api, ob, name)
    row["seconds"] = time.perf_counter() - t0
    return row


def run_takes_parallel(api, args, log, fresh, argv) -> int:
    """--jobs N: N processes bake the takes, this one among them. The first take is baked here (the
    clusters are built on it); then this process bakes takes from the front of the list while N - 1
    workers bake takes from its back on a copy of that scene, each merged in as it lands and the takes
    put in their order, --out saved after each. With --out-dir every take is a worker's."""
    import bpy

    rows, tmp, workers = [], tempfile.TemporaryDirectory(prefix="facelbs-jobs-"), Workers()
    tracks = [(k, t, n) for k, (t, n) in enumerate(zip(args.tracks, args.take_names))]
    ob = scene = None
    if args.out_dir:
        n_workers, base = args.jobs, None
    else:
        ob, scene, span = _first_take(api, args, log, fresh, tracks, rows)
        n_workers, base = args.jobs - 1, os.path.join(tmp.name, "base.blend")
        if rows[-1]["result"] == "ok":
            bpy.ops.wm.save_as_mainfile(filepath=base, check_existing=False, copy=True)
        else:
            tracks = []  # no take landed: nothing for a worker to start from
    started, t0 = {}, time.perf_counter()

    def launch(k, track, name):
        out = os.path.join(args.out_dir or tmp.name, f"{name}.blend")
        own = ["--track", track, "--take-name", name, "--out", out]
        if args.out_dir:
            workers.start(k, worker_argv(argv, own))
        else:
            own += ["--blend", base, "--mesh", ob.name, "--keep-clusters"]
            workers.start(k, worker_argv(argv, own, drop=("--blend", "--mesh")))
        started[k] = (track, name, out, time.perf_counter())

    def landed(k, warnings, reason):
        track, name, out, t_start = started.pop(k)
        row = {"k": k, "take": name, "seconds": time.perf_counter() - t_start}
        if reason:
            row["result"] = take_failed(name, track, reason)
        elif args.out_dir:
            row.update(warnings=warnings, result="ok")
            log("take", f"{name}: {out}")
        else:
            log("merge", api.pipeline.merge_take(ob, out, name).message)
            item = ob.facelbs.takes[api.pipeline.find_take(ob, name)]
            row.update(frames=int(round(item.frame_end - item.frame_start)) + 1, markers=item.n_markers,
                       warnings=warnings, result="ok")  # fmt: skip
            span[0], span[1] = min(span[0], item.frame_start), max(span[1], item.frame_end)
            _in_order(ob, rows + [row])
            if args.frame_range is None and fresh:
                scene.frame_start, scene.frame_end = int(math.floor(span[0])), int(math.ceil(span[1]))
            if args.out:
                save_blend(args, scene, args.out, log)
        rows.append(row)

    log("jobs", f"{len(tracks)} takes, {args.jobs} processes")
    try:
        while tracks or workers.running:
            while tracks and len(workers.running) < n_workers:
                launch(*tracks.pop())  # workers from the back
            if tracks and not args.out_dir:
                k, track, name = tracks.pop(0)  # this process from the front
                rows.append(bake_here(api, args, ob, scene, k, track, name, log, False, fresh, span))
                _in_order(ob, rows)
            else:
                time.sleep(0.05)
            for done in workers.finished():
                landed(*done)
    except KeyboardInterrupt:
        workers.stop()
        print(f"{PROG}: interrupted: the takes done are saved", file=sys.stderr, flush=True)
        return 130
    finally:
        workers.stop()
        tmp.cleanup()
    rows.sort(key=lambda r: r["k"])
    log("summary", f"{sum(r['result'] == 'ok' for r in rows)} of {len(rows)} takes "
        f"({time.perf_counter() - t0:.1f} s after the first)\n" + summary_table(rows))  # fmt: skip
    return 1 if any(r["result"] != "ok" for r in rows) else 0


def _in_order(ob, rows) -> None:
    """The batch's takes in the order of --track, where the first of them is (a worker's take lands when it
    is done, not in its turn)."""
    order = [r["take"] for r in sorted(rows, key=lambda r: r["k"]) if r["result"] == "ok"]
    takes = ob.facelbs.takes
    names = [t.name for t in takes]
    order = [n for n in order if n in names]
    if not order:
        return
    start = min(names.index(n) for n in order)
    for to, name in enumerate(order, start):
        at = [t.name for t in takes].index(name)
        if at != to:
            takes.move(at, to)


def main(argv=None) -> int:
    log = Log()
    api = None
    try:
        args = check_args(build_parser().parse_args(script_args(argv)))
        import bpy

        if args.blend:
            bpy.ops.wm.open_mainfile(filepath=args.blend)
        fresh = not bpy.data.filepath
        if fresh:
            # No .blend: an empty scene (the startup file's cube and light would be in the render).
            bpy.ops.wm.read_homefile(use_empty=True)
        api = load_addon()
        log(
            "blender",
            f"{bpy.app.version_string}, FaceLBS from {api.package!r}"
            + (f", {os.path.basename(bpy.data.filepath)}" if bpy.data.filepath else ", new scene"),
        )
        if args.jobs > 1 and len(args.tracks) > 1:
            code = run_takes_parallel(api, args, log, fresh, script_args(argv))
        else:
            code = run_takes(api, args, log, fresh)
        log("done", f"{log.elapsed():.1f} s")
        return code
    except UsageError as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr, flush=True)
        return 1
    except Exception as err:  # noqa: BLE001  (anything else is our bug: say so, with the traceback)
        if api is not None and isinstance(err, api.FaceLBSError):
            print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr, flush=True)
            return 1
        print(f"{PROG}: internal error: {type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        sys.stderr.flush()
        return 2
    finally:
        # bpy 4.5 as a module hangs at interpreter exit while add-on classes are registered.
        if api is not None:
            api.unregister()


if __name__ == "__main__":
    sys.exit(main())
