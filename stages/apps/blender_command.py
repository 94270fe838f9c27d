"""`gloss blender-addon --out gloss_blender.zip`: the Blender add-on (stages/apps/blender/), zipped
for Edit > Preferences > Add-ons > Install.

Registered through the `gloss.commands` entry point group: `register(subparsers, store_parent)`.
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

ADDON = Path(__file__).with_name("blender") / "gloss_blender"


def register(subparsers: argparse._SubParsersAction, store_parent: argparse.ArgumentParser) -> None:
    """Add the `blender-addon` command to `gloss`."""
    p = subparsers.add_parser(
        "blender-addon",
        help="write the Blender add-on (a zip to install in Blender)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("gloss_blender.zip"),
                   help="zip file to write (default: gloss_blender.zip)")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(fn=cmd_blender_addon)


def write_addon(out: Path, force: bool = False) -> list[str]:
    """Zip the add-on package into `out` (written whole or not at all); returns its members."""
    from stages.io.atomic import atomic_path

    out = Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists: pass --force to replace it, or choose another "
                              "--out")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent} is not a folder: create it, or choose another "
                                "--out")
    files = sorted(p for p in ADDON.glob("*.py"))
    members = [f"{ADDON.name}/{p.name}" for p in files]
    with atomic_path(out) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for path, member in zip(files, members, strict=True):
            info = zipfile.ZipInfo(member, date_time=(1980, 1, 1, 0, 0, 0))  # reproducible
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, path.read_bytes())
    return members


def cmd_blender_addon(args: argparse.Namespace) -> int:
    try:
        members = write_addon(args.out, args.force)
    except (FileExistsError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({', '.join(members)}): in Blender, Edit > Preferences > Add-ons > "
          "Install..., pick it and enable 'GLOSS texturing'; the panel is in the 3D View's "
          "sidebar (N), tab GLOSS")
    return 0
