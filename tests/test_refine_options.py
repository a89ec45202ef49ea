"""``hndr refine`` refuses options the chosen method does not read."""

from __future__ import annotations

import pytest

from compare.cli import main as cli_main
from compare.methods import METHODS, REFINE_OPTIONS
from compare.tiny_scene import write_tiny_bundle


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return write_tiny_bundle(tmp_path_factory.mktemp("b") / "tiny.npz", num_frames=4)


@pytest.mark.parametrize("extra,opt", [
    (["--config", "missing.json"], "--config"),
    (["--preset", "quick"], "--preset"),
    (["--device", "cuda"], "--device"),
    (["--resume"], "--resume"),
    (["--seed", "3"], "--seed"),
    (["--work-dir", "w"], "--work-dir"),
])
def test_zavg_refuses_options_it_ignores(bundle, tmp_path, capsys, extra, opt):
    out = tmp_path / "z.npz"
    rc = cli_main(["refine", str(bundle), "--method", "zavg", "--out", str(out), *extra])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"hndr refine: error: {opt}: method 'zavg'")
    assert not out.exists()  # refused before any work


def test_zavg_runs_with_the_options_it_takes(bundle, tmp_path):
    out = tmp_path / "z.npz"
    assert cli_main(["refine", str(bundle), "--method", "zavg", "--out", str(out),
                     "--frames", "stride:2", "--quiet"]) == 0
    assert out.exists()


def test_classic_refuses_device(bundle, tmp_path, capsys):
    rc = cli_main(["refine", str(bundle), "--method", "classic", "--out",
                   str(tmp_path / "c.npz"), "--device", "cuda"])
    assert rc == 2 and "--device: method 'classic' does not take" in capsys.readouterr().err


def test_registry_names_known_options():
    for spec in METHODS.values():
        assert spec.takes is None or set(spec.takes) <= set(REFINE_OPTIONS)
