"""The wheel (`pip install .`) ships the USD plugin, the tables and the remapped packages."""

import os
import subprocess
import sys
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_wheel_contains_plugin_tables_and_remapped_packages(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), ROOT],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    wheel = next(p for p in tmp_path.iterdir() if p.suffix == ".whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("usdsmits/schema/plugInfo.json", "usdsmits/schema/shaderDefs.usda",
                     "usdsmits/schema/generatedSchema.usda", "usdsmits/schema/usdviewPlugin/plugInfo.json",
                     "usdsmits/model/tables/highlight.npz", "usdsmits/model/tables/anisotropic.npz",
                     "usdsmits/converters/__init__.py", "usdsmits/patterns/texture.py",
                     "usdsmits/usd/usdview_plugin.py", "usdsmits/trace/scene.py"):
        assert required in names, required
    # every package of the source tree is in the wheel (a missing entry in pyproject's list would drop it)
    for folder in ("usdsmits", "converters"):
        for dirpath, _, files in os.walk(os.path.join(ROOT, folder)):
            if "__init__.py" in files and "__pycache__" not in dirpath:
                rel = os.path.relpath(dirpath, ROOT).replace(os.sep, "/")
                rel = rel.replace("converters", "usdsmits/converters", 1) if folder == "converters" else rel
                assert f"{rel}/__init__.py" in names, rel
    tops = {n.split("/", 1)[0] for n in names}
    assert "converters" not in tops and "schema" not in tops  # nothing generic in site-packages
