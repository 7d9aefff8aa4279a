"""The vendored front-end packages under ``vendor/``: fetch them again with ``npm pack`` and rewrite
``vendor/VENDOR.json``, or check the files against it.

The pages the service serves (Swagger UI at ``/docs``, the live viewer at ``/viewer``) load nothing
from a CDN, so they work on a network without the internet: the few files they need are copied, as
published, from the npm packages pinned in ``PACKAGES`` into ``vendor/<name>@<version>/`` (the
package's own layout, so relative imports between them still resolve), with each package's licence.
``VENDOR.json`` records each package's version, its tarball's integrity (npm's ``sha512-...``) and the
sha256 of every vendored file; a test checks the files against it. To update a package, change its
version here and run::

    python service/static/vendor.py            # npm pack each package, copy its files, rewrite VENDOR.json
    python service/static/vendor.py --check    # the files match VENDOR.json (no network)

The page templates name the vendored folders through ``VENDOR.json`` (``parco.service.routes.pages``),
so nothing else changes with a version.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
VENDOR = HERE / "vendor"
MANIFEST = VENDOR / "VENDOR.json"

PACKAGES: dict[str, tuple[str, tuple[str, ...]]] = {
    "three": (
        "0.187.0",
        (
            "LICENSE",
            "build/three.module.js",  # imports ./three.core.js (this release ships no minified builds)
            "build/three.core.js",
            "examples/jsm/controls/OrbitControls.js",
            "examples/jsm/loaders/GLTFLoader.js",
            "examples/jsm/utils/BufferGeometryUtils.js",  # imported by GLTFLoader
            "examples/jsm/utils/SkeletonUtils.js",  # imported by GLTFLoader
        ),
    ),
    "swagger-ui-dist": (
        "5.35.0",
        (
            "LICENSE",
            "NOTICE",
            "swagger-ui-bundle.js",
            "swagger-ui-bundle.js.LICENSE.txt",  # the licences of what the bundle contains
            "swagger-ui.css",
            "favicon-32x32.png",
        ),
    ),
}
"""npm package -> (pinned version, the files of it the pages use, relative to the package root)."""


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def folder(name: str, version: str) -> Path:
    """Where a package's files are vendored."""
    return VENDOR / f"{name}@{version}"


def fetch(name: str, version: str, files: tuple[str, ...], work: Path) -> dict:
    """``npm pack name@version`` into ``work``, its tarball checked against npm's integrity, and the
    listed files copied out; the package's VENDOR.json entry."""
    out = subprocess.run(
        ["npm", "pack", f"{name}@{version}", "--json", "--pack-destination", str(work)],
        capture_output=True,
        text=True,
        check=True,
    )
    info = json.loads(out.stdout)[0]
    tarball = work / info["filename"]
    algorithm, _, digest = info["integrity"].partition("-")
    actual = base64.b64encode(hashlib.new(algorithm, tarball.read_bytes()).digest()).decode()
    if actual != digest:
        raise SystemExit(f"{tarball.name}: {algorithm} {actual} differs from npm's integrity {digest}")
    dest = folder(name, version)
    shutil.rmtree(dest, ignore_errors=True)
    with tarfile.open(tarball) as tar:
        for rel in files:
            member = tar.extractfile(f"package/{rel}")
            if member is None:
                raise SystemExit(f"{name}@{version} has no file {rel}")
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(member.read())
    return {
        "name": name,
        "version": version,
        "integrity": info["integrity"],
        "folder": dest.relative_to(VENDOR).as_posix(),
        "files": {rel: sha256(dest / rel) for rel in files},
    }


def update() -> dict:
    """Fetch every package of ``PACKAGES``, remove folders of other versions, rewrite VENDOR.json."""
    with tempfile.TemporaryDirectory() as tmp:
        entries = [fetch(name, version, files, Path(tmp)) for name, (version, files) in PACKAGES.items()]
    keep = {e["folder"] for e in entries}
    for old in VENDOR.iterdir():
        if old.is_dir() and old.name not in keep:
            shutil.rmtree(old)
    doc = {
        "about": "Front-end packages vendored from npm (no CDN at run time); "
        "update with: python service/static/vendor.py",
        "packages": entries,
    }
    MANIFEST.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def check() -> list[str]:
    """What differs between the vendored files and VENDOR.json (empty: they match)."""
    doc = json.loads(MANIFEST.read_text())
    problems = []
    for entry in doc["packages"]:
        for rel, digest in entry["files"].items():
            path = VENDOR / entry["folder"] / rel
            if not path.is_file():
                problems.append(f"{entry['folder']}/{rel} is missing")
            elif sha256(path) != digest:
                problems.append(f"{entry['folder']}/{rel} differs from its sha256 in VENDOR.json")
    return problems


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="only check the files against VENDOR.json")
    args = p.parse_args(argv)
    if args.check:
        problems = check()
        print("\n".join(problems) or "vendored files match VENDOR.json")
        sys.exit(1 if problems else 0)
    doc = update()
    for e in doc["packages"]:
        size = sum((VENDOR / e["folder"] / rel).stat().st_size for rel in e["files"])
        print(f"{e['name']}@{e['version']}: {len(e['files'])} files, {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
