"""A shared checkpoint cannot run code: every reader loads with
``weights_only=True``. The malicious file's pickle would create a marker file on an unsafe load;
each CLI refuses it with one line and exit status 2, each library call with an error naming the
file, and the marker never appears."""

from __future__ import annotations

import pytest
import torch

from train import cli, evaluate, ppo
from train.checkpoint import CheckpointError, load_checkpoint_file
from train.policy import load_policy
from tools import export_policy


class CreatesFile:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):  # what an unsafe torch.load would call: open(path, "w")
        return (open, (self.path, "w"))


@pytest.fixture()
def malicious(tmp_path):
    marker = tmp_path / "created_by_the_pickle"
    path = tmp_path / "shared.pt"
    torch.save({"agent": CreatesFile(marker), "configs": {}, "counters": {}, "curriculum": torch.zeros(3),
                "algorithm": "ppo", "rsl_rl": CreatesFile(marker)}, path)
    # The file is a real threat: an unsafe load runs it.
    torch.load(path, weights_only=False)
    assert marker.exists()
    marker.unlink()
    return path, marker


CLIS = {
    "train.sac --resume": lambda p, d: cli.main(["--env", "toy", "--device", "cpu", "--resume", p, "--log-dir", d]),
    "train.sac --init-from": lambda p, d: cli.main(["--env", "toy", "--device", "cpu", "--init-from", p, "--log-dir", d]),
    "train.ppo --resume": lambda p, d: ppo.main(["--device", "cpu", "--resume", p, "--log-dir", d]),
    "train.evaluate": lambda p, d: evaluate.main([p, "--device", "cpu", "--out", d]),
    "tools.export_policy": lambda p, d: export_policy.main([p, "--format", "onnx", "--out", f"{d}.onnx"]),
}


@pytest.mark.parametrize("reader", sorted(CLIS))
def test_every_cli_refuses_a_checkpoint_that_would_run_code(reader, malicious, tmp_path, capsys):
    path, marker = malicious
    with pytest.raises(SystemExit) as exit_:
        CLIS[reader](str(path), str(tmp_path / "out"))
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "io.open" in err and str(path) in err and "Traceback" not in err, err
    assert not marker.exists()


@pytest.mark.parametrize("reader", [load_policy, ppo.load_ppo_policy, load_checkpoint_file])
def test_every_library_reader_refuses_it_naming_the_file(reader, malicious):
    path, marker = malicious
    with pytest.raises(CheckpointError, match=f"checkpoint {path} asks for io.open"):
        reader(str(path))
    assert not marker.exists()
