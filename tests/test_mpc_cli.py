"""`gpfactors mpc` end to end: a tiny CGPDM, a reference folder in the real layout, the pinned JSON keys."""

import json
import math

import numpy as np
import pytest
from mpc_model import reference, tiny_model

from gpfactors.cli import main
from gpfactors.sim.dataset import write_cloth_dataset

KEYS = ["corner_rms_m", "replay_corner_rms_m", "open_loop_plan_corner_rms_m", "tracking_error", "replay_error",
        "step_ms", "solver", "horizon", "mismatch"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mpc_cli")
    _, model_path, _ = tiny_model()
    ref = reference()
    short = type(ref)(index=4, states=ref.states[:12], controls=ref.controls[:12], source="test")
    write_cloth_dataset(folder / "ref", [short], tag="mpc_ref")
    return model_path, folder / "ref", folder


def _args(model, ref, out_json, *extra):
    return ["mpc", "--model", str(model), "--task", "track", "--reference", str(ref), "--trajectory", "4",
            "--json", str(out_json), "--samples", "16", "--iterations", "1", "--horizon", "5", *extra]


def test_mpc_writes_the_pinned_keys_and_the_animation(files, capsys):
    model, ref, folder = files
    out_json, out_dir = folder / "mpc.json", folder / "out"
    rc = main(_args(model, ref, out_json, "--mismatch", "mass=1.3,stiffness=0.7", "--out", str(out_dir)))
    assert rc == 0
    assert "per decision" in capsys.readouterr().out
    payload = json.loads(out_json.read_text())
    assert set(KEYS) <= set(payload)
    for key in KEYS[:6]:
        assert isinstance(payload[key], float) and math.isfinite(payload[key]) and payload[key] >= 0
    assert payload["solver"] == "sampling" and payload["horizon"] == 5
    assert payload["mismatch"] == {"mass": 1.3, "stiffness": 0.7, "damping": 1.0}
    assert (out_dir / "mpc.gif").stat().st_size > 1000
    runs = np.load(out_dir / "executed.npz")
    assert runs["mpc_states"].shape == (12, 192) and runs["replay_states"].shape == (12, 192)


def test_mpc_graph_solver_on_the_lower_edge(files):
    model, ref, folder = files
    out_json = folder / "graph.json"
    rc = main(_args(model, ref, out_json, "--solver", "graph", "--observe", "lower_edge", "--obs-noise", "0.002"))
    assert rc == 0
    payload = json.loads(out_json.read_text())
    assert payload["solver"] == "graph" and payload["observe"] == "lower_edge"
    assert all(math.isfinite(payload[k]) for k in KEYS[:6])


@pytest.mark.parametrize("change, flag", [
    (("--mismatch", "mass=1.3,gravity=2"), "--mismatch"),
    (("--obs-noise", "-1"), "--obs-noise"),
    (("--trajectory", "9"), "--trajectory"),
    (("--horizon", "0"), "--horizon"),
    (("--refine", "-1"), "--refine"),
])
def test_bad_input_is_one_line_naming_the_flag(files, capsys, change, flag):
    model, ref, folder = files
    args = _args(model, ref, folder / "bad.json")
    if change[0] in args:
        args[args.index(change[0]) + 1] = change[1]
    else:
        args += list(change)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"gpfactors mpc: error: {flag}"), err
    assert not (folder / "bad.json").exists()


def test_unknown_task_model_of_another_kind_and_wrong_dimension(files, capsys, tmp_path):
    model, ref, _ = files
    args = _args(model, ref, tmp_path / "x.json")
    bad_task = list(args)
    bad_task[bad_task.index("--task") + 1] = "fold"
    with pytest.raises(SystemExit) as exc:
        main(bad_task)
    assert exc.value.code == 2 and "--task" in capsys.readouterr().err
    other = tmp_path / "other.npz"
    np.savez(other, meta_json=np.array(json.dumps({"model_type": "humanoid_dbn"})))
    wrong_model = list(args)
    wrong_model[wrong_model.index("--model") + 1] = str(other)
    assert main(wrong_model) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("gpfactors mpc: error: --model") and err.count("\n") == 0, err
    small = reference()
    six = type(small)(index=0, states=small.states[:5, :108], controls=small.controls[:5], source="test")
    write_cloth_dataset(tmp_path / "six", [six], tag="six")
    wrong_dim = list(args)
    wrong_dim[wrong_dim.index("--reference") + 1] = str(tmp_path / "six")
    wrong_dim[wrong_dim.index("--trajectory") + 1] = "0"
    assert main(wrong_dim) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("gpfactors mpc: error: --reference") and "108" in err, err


def test_a_blow_up_is_reported_and_no_json_written(files, capsys, tmp_path):
    model, ref, _ = files
    out_json = tmp_path / "blown.json"
    rc = main(_args(model, ref, out_json, "--mismatch", "stiffness=10"))
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("gpfactors mpc: error:") and "blew up" in err and err.count("\n") == 0
    assert not out_json.exists()
