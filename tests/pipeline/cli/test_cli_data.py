"""``lapose data``: bad arguments are refused before anything is rendered or written."""
import pytest

from pipeline.cli.main import main


def test_cli_rejects_bad_arguments_before_rendering(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["data", "generate", "--out", str(blocker), "--images", "2"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(blocker / "sub"), "--images", "2"]) == 2
    assert "not writable" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "0"]) == 2
    assert "--images" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "1", "--intrinsics", "wide"]) == 2
    assert "--intrinsics" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "1", "--categories", "cup"]) == 2
    assert "unknown category" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "1", "--library-seed", "-1"]) == 2
    assert "--library-seed must be >= 0" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "1", "--backgrounds",
                 str(tmp_path / "nope")]) == 2
    assert "--backgrounds" in capsys.readouterr().err
    (tmp_path / "meshes" / "cup").mkdir(parents=True)
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "1", "--meshes",
                 str(tmp_path / "meshes")]) == 2
    assert "sub-folders must be category names" in capsys.readouterr().err
    assert main(["data", "sequence", "--out", str(tmp_path / "s"), "--frames", "0"]) == 2
    assert main(["data", "sequence", "--out", str(tmp_path / "s"), "--frames", "2", "--pool-size", "-1"]) == 2
    assert "--pool-size must be >= 0" in capsys.readouterr().err
    assert main(["data", "sequence", "--out", str(tmp_path / "s"), "--frames", "2", "--object-looks", "object"]) == 2
    assert "--object-looks object needs --appearance varied" in capsys.readouterr().err
    assert main(["data", "prepare", "--data", str(tmp_path / "missing")]) == 2
    assert not (tmp_path / "d" / "train").exists() and not (tmp_path / "s" / "frames").exists()



def test_cli_rejects_an_unknown_appearance(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", "generate", "--out", str(tmp_path / "d"), "--images", "1", "--appearance", "fancy"])
    assert exc.value.code == 2 and "--appearance" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()

