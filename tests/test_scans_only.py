"""A session of scans alone (no photos, no camera, no speech) fits them: README's promise that
`--only meshes` needs only the scans, which the fit's use of the photos must not break."""

from __future__ import annotations

import json

import pytest

from pipeline.cli import main
from studio.scanner import scan_points
from visemesh.formats import write_ply
from visemesh.speech.phonemes import PHONES

pytestmark = pytest.mark.slow


def test_scans_alone_run_to_their_meshes(tmp_path, capsys):
    session = tmp_path / "scans_only"
    (session / "scans").mkdir(parents=True)
    # two visemes of a user inventory: the studio's neutral and closed lips
    rows = {"rest": [p for p in PHONES if p not in ("M", "B", "P")], "closed": ["M", "B", "P"]}
    body = "\n".join(f"{k} = {json.dumps(v)}" for k, v in rows.items())
    (session / "two.toml").write_text(f'visemes = ["rest", "closed"]\n[phonemes]\n{body}\n')
    for name, shape in (("rest", "sil"), ("closed", "PP")):
        write_ply(session / "scans" / f"{name}.ply", scan_points(shape))
    (session / "session.toml").write_text(
        '[session]\nname = "scans_only"\nvisemes = "two.toml"\n\n[capture]\nsource = "files"\n'
    )
    code = main(["--workspace", str(tmp_path / "ws"), "run", str(session), "--only", "meshes"])
    out, err = capsys.readouterr()
    assert code == 0, err
    published = tmp_path / "ws" / "out" / "scans_only"
    assert (published / "meshes" / "closed.ply").is_file()
    report = json.loads((published / "reports" / "fit_closed.json").read_text())
    assert "photo_lips" not in report  # no photo: fitted from the scan alone
    assert report["errors"]["face"]["mean_mm"] < 1.0
