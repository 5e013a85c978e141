"""pipeline.extension without Blender: the add-on build refuses to ship without a listed shared file."""
import pytest

from lapose.errors import UserError
from pipeline import extension


def test_build_fails_on_a_missing_shared_file(tmp_path, monkeypatch):
    monkeypatch.setattr(extension, "VENDORED", (*extension.VENDORED, "formats/gone.py"))
    with pytest.raises(UserError, match=r"shared core file\(s\) formats/gone.py are missing"):
        extension.stage_extension(tmp_path)
    assert list(tmp_path.iterdir()) == []  # refused before anything is staged


def test_every_listed_shared_file_exists():
    package = extension.repo_root() / "lapose"
    assert [rel for rel in extension.VENDORED if not (package / rel).exists()] == []


def test_the_export_command_offers_the_formats_the_library_writes():
    from pipeline.cli import export

    assert export.AR_FORMATS == tuple(extension.FORMAT_SUFFIXES)
