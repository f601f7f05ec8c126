"""Test helpers: paths of the real data in ../shared/data, small catalogs, store comparison."""
from __future__ import annotations

import contextlib
import logging
import os
import socket

import shutil
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
YCB = SHARED / "meshes" / "ycb"
AWKWARD = SHARED / "meshes" / "awkward"
BUNDLED = REPO / "catalog"


def write_catalog(folder: Path, meshes: dict[str, Path], *, params: dict | None = None,
                  extra_sources: dict | None = None, units: str = "m", masses: dict | None = None) -> Path:
    """Copy ``meshes`` (object_id -> file) under ``folder/meshes/<id>/`` and write a catalog."""
    folder.mkdir(parents=True, exist_ok=True)
    for oid, src in meshes.items():
        d = folder / "meshes" / oid
        d.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, d / f"model{Path(src).suffix.lower()}")
    source = {"kind": "meshes", "glob": "meshes/*/model.*", "units": units, "id": "{parent}"}
    if masses:
        (folder / "masses.csv").write_text("object,mass_kg\n" + "".join(f"{k},{v}\n" for k, v in masses.items()))
        source["masses"] = "masses.csv"
    cat = {"sources": {"test": source, **(extra_sources or {})},
           "params": params or {"grasps": {"n_grasps": 20}}}
    path = folder / "catalog.yaml"
    path.write_text(yaml.safe_dump(cat, sort_keys=False))
    return path


def ycb(name: str) -> Path:
    """A bundled (geometry-only) YCB mesh of the repo, falling back to ../shared/data."""
    p = BUNDLED / "meshes" / "ycb" / name / "model.obj"
    return p if p.exists() else YCB / name / "textured.obj"


def dataset_files(store: Path) -> dict[str, bytes]:
    """Bytes of every committed dataset file (relative path -> bytes) named by current.json."""
    import json

    cur = json.loads((store / "current.json").read_text())
    out = {}
    for name, info in cur["datasets"].items():
        root = store / info["path"]
        for p in sorted(root.rglob("*")):
            if p.is_file():
                out[f"{name}/{p.relative_to(root)}"] = p.read_bytes()
    return out


@contextlib.contextmanager
def moto_s3(bucket: str):
    """A moto S3 server on 127.0.0.1 with one ``bucket``; endpoint and credentials in
    ``os.environ`` while it runs (what s3fs/botocore read in this process, its subprocesses and
    the Dask workers started after). Yields ``(env, storage_options)``. s3fs and moto are dev
    dependencies: a missing one fails the tests, it never skips them."""
    import fsspec
    import moto.server

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = moto.server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL_S3": endpoint}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        options = {"endpoint_url": endpoint, "key": "testing", "secret": "testing"}
        fsspec.filesystem("s3", skip_instance_cache=True, **options).mkdir(bucket)
        yield env, options
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()
