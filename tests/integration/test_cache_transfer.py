"""``ddbench cache export / import`` (issue #41 item 2, the cache part): a trained model moves to another
cache and is found there without training; a corrupt file, a file of other code and a member outside the
cache are one-line errors, exit 2, with nothing written."""

from __future__ import annotations

import io
import json
import tarfile

import pytest

from ddbench import cache_transfer
from ddbench.cli import main
from ddbench.provenance import code_hash


def _cache(root):
    (root / "models" / "ridge-tiny-0123").mkdir(parents=True)
    (root / "models" / "ridge-tiny-0123" / "model.json").write_text('{"model": "ridge"}')
    (root / "data" / "quick-train-abcd").mkdir(parents=True)
    (root / "data" / "quick-train-abcd" / "flight-0.parquet").write_bytes(b"PAR1 data")
    (root / "native").mkdir()
    (root / "native" / "unet.so").write_bytes(b"machine code")   # machine-specific: stays behind
    return root


def run(capsys, *args):
    with pytest.raises(SystemExit) as ei:
        main(list(args))
        raise SystemExit(0)
    cap = capsys.readouterr()
    return ei.value.code or 0, cap.out, cap.err


def test_export_then_import_moves_every_entry_and_keeps_what_is_there(tmp_path, capsys):
    src, dst, f = _cache(tmp_path / "a"), tmp_path / "b", tmp_path / "cache.tar.gz"
    code, out, _ = run(capsys, "cache", "export", str(f), "--cache", str(src), "--json")
    assert code == 0 and json.loads(out)["entries"] == ["data/quick-train-abcd", "models/ridge-tiny-0123"]
    (dst / "models" / "ridge-tiny-0123").mkdir(parents=True)
    (dst / "models" / "ridge-tiny-0123" / "model.json").write_text("mine")
    code, out, _ = run(capsys, "cache", "import", str(f), "--cache", str(dst), "--json")
    res = json.loads(out)
    assert code == 0 and res["added"] == ["data/quick-train-abcd"] and res["kept"] == ["models/ridge-tiny-0123"]
    assert (dst / "data" / "quick-train-abcd" / "flight-0.parquet").read_bytes() == b"PAR1 data"
    assert (dst / "models" / "ridge-tiny-0123" / "model.json").read_text() == "mine"     # not overwritten
    assert not (dst / "native").exists() and not list(dst.glob(".import-*"))


def _tar(path, manifest, members=()):
    with tarfile.open(path, "w:gz") as tar:
        for name, data in [("manifest.json", json.dumps(manifest).encode()), *members]:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


@pytest.mark.parametrize("kind, word", [
    ("corrupt", "not a readable gzip'd tar"),
    ("other-code", "made by code hash"),
    ("outside", "is not a file inside a listed cache entry"),
    ("no-manifest", "not a ddbench cache export"),
])
def test_bad_files_are_one_line_exit_2_and_add_nothing(tmp_path, capsys, kind, word):
    f = tmp_path / "c.tar.gz"
    good = {"format": cache_transfer.FORMAT, "code_hash": code_hash(), "entries": ["models/x"]}
    if kind == "corrupt":
        f.write_bytes(b"\x1f\x8b not really gzip")
    elif kind == "other-code":
        _tar(f, {**good, "code_hash": "0" * 16}, [("models/x/model.json", b"{}")])
    elif kind == "outside":
        _tar(f, good, [("models/x/model.json", b"{}"), ("../../evil.txt", b"!")])
    else:
        with tarfile.open(f, "w:gz") as tar:
            info = tarfile.TarInfo("models/x/model.json")
            tar.addfile(info, io.BytesIO(b""))
    dst = tmp_path / "cache"
    code, _, err = run(capsys, "cache", "import", str(f), "--cache", str(dst))
    assert code == 2 and word in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (dst / "models").exists() and not (tmp_path / "evil.txt").exists()
