"""`usdsmits demo` (what `make demo` runs) writes its pictures and summary."""

import json
import os

from usdsmits.cli.main import main


def test_demo_writes_contact_sheet_and_summary(tmp_path):
    assert main(["demo", "-o", str(tmp_path), "--size", "24", "--spp", "2"]) == 0
    for name in ("materials.png", "materials.exr", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "copper" in summary["materials"]
    assert any(m.endswith("(USD)") for m in summary["materials"])  # the USD examples rendered too
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]  # nothing partial left behind


def test_demo_bad_output_folder_is_one_line_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "-o", str(blocker / "out"), "--size", "8", "--spp", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("usdsmits demo:")
