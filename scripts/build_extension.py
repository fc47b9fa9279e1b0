#!/usr/bin/env python3
"""Build the FaceLBS extension zip with Blender's own extension tool.

Run it with the Python of a venv that has the ``bpy`` wheel (``.venv`` or
``.venv45``): Blender's ``blender_ext.py`` (the code behind
``blender --command extension build``) ships inside that wheel and is what
validates and packs the extension, so the zip is exactly what Blender accepts.

    .venv/bin/python scripts/build_extension.py [--platform linux-x64 ...] [--output-dir DIR]

Steps: stage blender_manifest.toml and the contents of addon/ (so
addon/__init__.py lands at the zip root), fetch the bundled wheels with
``pip download`` into a cache (<repo>/wheels/<platform>/, reused when present),
write their paths into the staged manifest, validate, build, validate the zip.
The last line on stdout is the zip path.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = "blender_manifest.toml"

# Wheels bundled into the extension: one exact pin per line (exact so the cache
# lookup is a file-name match and builds are reproducible). numpy ships with
# Blender (1.26 in 4.5 and 5.0) and is never bundled; --no-deps keeps it out.
PACKAGES = [
    "opencv-contrib-python-headless==4.11.0.86",  # 4.12+ is built against numpy 2
    "scipy==1.17.1",  # KD-trees, sparse graphs, filters; this release still supports numpy 1.26
]

# Blender platform -> pip platform tags. manylinux_2_28 matches the glibc Blender
# itself needs on Linux; manylinux2014 (glibc 2.17) wheels are accepted too.
PIP_PLATFORMS = {
    "linux-x64": ["manylinux2014_x86_64", "manylinux_2_28_x86_64"],
    "linux-arm64": ["manylinux2014_aarch64", "manylinux_2_28_aarch64"],
    "windows-x64": ["win_amd64"],
    "windows-arm64": ["win_arm64"],
    "macos-x64": ["macosx_13_0_x86_64"],
    "macos-arm64": ["macosx_13_0_arm64"],
}
PYTHON_VERSION = "3.11"  # Blender 4.5 and 5.0 both embed CPython 3.11


class BuildError(Exception):
    pass


def log(msg: str) -> None:
    print(f"build_extension: {msg}", file=sys.stderr, flush=True)


def find_blender_ext() -> tuple[Path, Path | None]:
    """(blender_ext.py, Blender's valid-tags file or None) from the bpy wheel of this interpreter."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError(
            f"bpy is not installed for {sys.executable}; run this script with the venv Python "
            "(e.g. .venv/bin/python scripts/build_extension.py)"
        )
    bpy_dir = Path(list(spec.submodule_search_locations)[0])
    # bpy/<major.minor>/scripts/...: the version directory is found, not assumed.
    found = sorted(bpy_dir.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if len(found) != 1:
        raise BuildError(f"expected one bl_pkg/cli/blender_ext.py under {bpy_dir}, found {len(found)}")
    cli = found[0]
    scripts = cli.parents[3]
    tags = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    return cli, (tags if tags.is_file() else None)


def _dist_prefix(requirement: str) -> tuple[str, str]:
    name, sep, version = requirement.partition("==")
    if not sep or not name.strip() or not version.strip():
        raise BuildError(f"PACKAGES entry {requirement!r} must be an exact pin 'name==version'")
    # Wheel file names use the normalized distribution name (PEP 427/503).
    return re.sub(r"[-_.]+", "_", name.strip()).lower(), version.strip()


def _cached_wheel(cache: Path, requirement: str) -> Path | None:
    dist, version = _dist_prefix(requirement)
    hits = [p for p in cache.glob("*.whl") if p.name.lower().startswith(f"{dist}-{version}-".lower())]
    if len(hits) > 1:
        raise BuildError(
            f"several cached wheels for {requirement} in {cache}: "
            + ", ".join(p.name for p in hits)
            + " (delete the wrong ones)"
        )
    return hits[0] if hits else None


def obtain_wheel(requirement: str, platform: str, cache_root: Path) -> Path:
    cache = cache_root / platform
    cache.mkdir(parents=True, exist_ok=True)
    hit = _cached_wheel(cache, requirement)
    if hit is not None:
        log(f"cached  {hit.relative_to(cache_root)}")
        return hit
    # Download into a scratch dir first so an interrupted download never
    # leaves a partial file that a later build would take for a cache hit.
    with tempfile.TemporaryDirectory(dir=cache, prefix=".download-") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--only-binary=:all:",
            "--no-deps",
            "--python-version",
            PYTHON_VERSION,
            "--dest",
            tmp,
        ]
        for tag in PIP_PLATFORMS[platform]:
            cmd += ["--platform", tag]
        cmd.append(requirement)
        log(f"download {requirement} for {platform}")
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if proc.returncode != 0:
            raise BuildError(f"pip download of {requirement} for {platform} failed:\n{proc.stdout}")
        got = list(Path(tmp).glob("*.whl"))
        if len(got) != 1:
            raise BuildError(f"pip download of {requirement} for {platform} gave {len(got)} wheels")
        dest = cache / got[0].name
        os.replace(got[0], dest)
    if _cached_wheel(cache, requirement) != dest:
        raise BuildError(f"downloaded {dest.name} does not match the pin {requirement}")
    return dest


def generated_manifest_text(platforms: list[str], wheel_names: list[str]) -> tuple[str, str]:
    plat = "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]"
    wheels = "wheels = [\n" + "".join(f'  "./wheels/{n}",\n' for n in wheel_names) + "]"
    return plat, wheels


_KEY_RE = {key: re.compile(rf"^{key}\s*=\s*\[[^\]]*\]", re.M) for key in ("platforms", "wheels")}


def rewrite_manifest(text: str, platforms_line: str, wheels_block: str) -> str:
    """Replace (or add) the top-level platforms/wheels arrays; everything else stays as written."""
    for key, new in (("platforms", platforms_line), ("wheels", wheels_block)):
        if _KEY_RE[key].search(text):
            text = _KEY_RE[key].sub(lambda _m, new=new: new, text, count=1)
        else:
            # Top-level keys must precede the first [table].
            m = re.search(r"^\[", text, re.M)
            at = m.start() if m else len(text)
            text = text[:at] + new + "\n\n" + text[at:]
    return text


def run_cli(cli: Path, args: list[str], what: str, stage: Path | None = None) -> str:
    proc = subprocess.run(
        [sys.executable, str(cli), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    if proc.returncode != 0:
        out = proc.stdout.strip()
        if stage is not None:
            # Name the file the user edits, not the throwaway staged copy.
            out = out.replace(str(stage / MANIFEST), str(ROOT / MANIFEST)).replace(str(stage), "<stage>")
        raise BuildError(f"Blender's extension {what} failed (exit {proc.returncode}):\n{out}")
    return proc.stdout


def build(platforms: list[str], output_dir: Path, cache_root: Path, update_manifest: bool = False) -> Path:
    cli, tags = find_blender_ext()
    tag_args = ["--valid-tags", str(tags)] if tags else []
    src_manifest = ROOT / MANIFEST
    if not src_manifest.is_file():
        raise BuildError(f"{src_manifest} not found")
    addon_dir = ROOT / "addon"
    if not (addon_dir / "__init__.py").is_file():
        raise BuildError(f"{addon_dir / '__init__.py'} not found")

    wheels: list[Path] = []
    for platform in platforms:
        for req in PACKAGES:
            w = obtain_wheel(req, platform, cache_root)
            # A pure-Python wheel is the same file for every platform: list it once.
            if w.name not in {x.name for x in wheels}:
                wheels.append(w)

    text = src_manifest.read_text(encoding="utf-8")
    plat_line, wheels_block = generated_manifest_text(platforms, [w.name for w in wheels])
    staged_text = rewrite_manifest(text, plat_line, wheels_block)
    if staged_text != text:
        if update_manifest:
            src_manifest.write_text(staged_text, encoding="utf-8")
            log(f"updated platforms/wheels in {src_manifest}")
        else:
            log(
                f"note: {MANIFEST} in the repo lists other platforms/wheels than this build; "
                "run with --update-manifest to refresh it"
            )

    output_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="facelbs-stage-") as tmp:
        stage = Path(tmp) / "facelbs"
        shutil.copytree(addon_dir, stage, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.pyo"))
        if (stage / MANIFEST).exists() or (stage / "wheels").exists():
            raise BuildError(f"addon/ must not contain {MANIFEST} or wheels/ (they are generated)")
        (stage / MANIFEST).write_text(staged_text, encoding="utf-8")
        (stage / "wheels").mkdir()
        for w in wheels:
            shutil.copyfile(w, stage / "wheels" / w.name)

        manifest = tomllib.loads(staged_text)
        zip_path = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
        if zip_path.exists():
            zip_path.unlink()  # a stale zip must not survive a failed build
        run_cli(cli, ["validate", str(stage), *tag_args], "validate (staged source)", stage)
        out = run_cli(
            cli, ["build", "--source-dir", str(stage), "--output-dir", str(output_dir), *tag_args], "build", stage
        )
        if not zip_path.is_file():
            raise BuildError(f"Blender's build reported success but {zip_path} is missing:\n{out.strip()}")
    run_cli(cli, ["validate", str(zip_path), *tag_args], "validate (built zip)")
    return zip_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--platform",
        action="append",
        choices=sorted(PIP_PLATFORMS),
        dest="platforms",
        help="Blender platform to bundle wheels for (repeatable; default linux-x64)",
    )
    ap.add_argument("--output-dir", type=Path, default=ROOT / "dist", help="where the zip goes (default dist/)")
    ap.add_argument(
        "--wheel-cache",
        type=Path,
        default=ROOT / "wheels",
        help="downloaded wheels, reused when present (default wheels/, gitignored)",
    )
    ap.add_argument(
        "--update-manifest",
        action="store_true",
        help="also write the generated platforms/wheels into the repo's blender_manifest.toml",
    )
    args = ap.parse_args(argv)
    platforms = list(dict.fromkeys(args.platforms or ["linux-x64"]))
    try:
        zip_path = build(platforms, args.output_dir.resolve(), args.wheel_cache.resolve(), args.update_manifest)
    except BuildError as err:
        print(f"build_extension: error: {err}", file=sys.stderr)
        return 1
    log(f"built {zip_path} ({zip_path.stat().st_size / 1e6:.1f} MB)")
    print(zip_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
