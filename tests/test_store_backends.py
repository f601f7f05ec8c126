"""The store's backend checks (tests/store_backend_checks.py) on a local folder and on S3
(moto's server on loopback, through s3fs, as in tests/test_object_store.py)."""
from __future__ import annotations

import uuid

import pytest

from graspforge.pipeline.backends import FsspecBackend, LocalBackend
from graspforge.pipeline.store import Store
from tests.helpers import moto_s3
from tests.store_backend_checks import SCHEMA, BackendChecks

BUCKET = "graspforge-backend-checks"


class TestLocalBackend(BackendChecks):
    @pytest.fixture
    def store(self, tmp_path):
        s = Store(tmp_path / "store")
        assert isinstance(s.backend, LocalBackend)
        return s

    @pytest.fixture
    def unwritable_store(self, tmp_path):
        (tmp_path / "afile").write_text("not a folder")
        return Store(tmp_path / "afile" / "store")

    def test_file_urls_and_plain_paths_are_local_folders(self, tmp_path):
        assert Store(f"file://{tmp_path}/s").root == Store(tmp_path / "s").root == (tmp_path / "s").resolve()


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server with one bucket (once for the module); its endpoint is passed as
    storage options too, so no cached s3fs instance of another module's server is reused."""
    with moto_s3(BUCKET) as (_, options):
        yield options


class TestS3Backend(BackendChecks):
    @pytest.fixture
    def store(self, s3):
        s = Store(f"s3://{BUCKET}/{uuid.uuid4().hex}", storage_options=s3)
        assert isinstance(s.backend, FsspecBackend)
        return s

    @pytest.fixture
    def unwritable_store(self, s3):
        return Store(f"s3://no-such-bucket-{uuid.uuid4().hex[:12]}/store", storage_options=s3)

    def test_the_root_is_the_url_and_refuses_path_joins(self, store):
        assert str(store.root).startswith(f"s3://{BUCKET}/") and store.exclusive_create
        with pytest.raises(TypeError, match="object storage"):
            store.root / "current.json"

    def test_a_version_is_complete_once_its_marker_is_written(self, store):
        info = store.commit_table("robustness", 1, "v1", [], SCHEMA)
        rec = store.read_json(info["path"] + ".complete.json")
        assert rec["files"] == info["files"] and rec["rows"] == info["rows"] == 0 and rec["written"]
        store.remove(info["path"] + ".complete.json")
        assert not store.has_version(info["path"])
