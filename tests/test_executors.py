"""gpfactors.executors: the serial, process and ray backends give the same results, retry a
task whose worker is killed, report it by name when it dies again; Ray absent -> the
install hint. Ray tests run on one local two-node cluster (one CPU each) per module."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import executor_tasks
from gpfactors.cli import main
from gpfactors.executors import ExecutorOptions, WorkerLostError, make_executor, run_tasks

REPO = Path(__file__).resolve().parents[1]


def _without_timings(x):
    """A JSON log without its wall-clock figures (keys ending in "seconds")."""
    if isinstance(x, dict):
        return {k: _without_timings(v) for k, v in x.items() if not k.endswith("seconds")}
    if isinstance(x, list):
        return [_without_timings(v) for v in x]
    return x


def _files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_process_backend_matches_serial_in_task_order():
    tasks = list(range(7))
    serial = run_tasks(executor_tasks.square, tasks, ExecutorOptions(backend="serial"))
    with make_executor(backend="process", workers=2) as ex:
        first = ex.map(executor_tasks.square, tasks)
        again = ex.map(executor_tasks.square, tasks[::-1])  # the same workers, a second batch
    assert serial == first == [t * t for t in tasks]
    assert again == [t * t for t in tasks[::-1]]


def test_a_task_exception_propagates_unchanged_and_is_not_retried():
    with make_executor(backend="process", workers=2) as ex:
        with pytest.raises(ValueError, match="task 3 failed on purpose"):
            ex.map(executor_tasks.fail, [3])
        assert ex.map(executor_tasks.square, [2, 3]) == [4, 9]  # the executor still works


def test_a_killed_process_worker_has_its_task_retried(tmp_path):
    marker = tmp_path / "attempt"
    killed = []

    def killer():  # kill the worker from outside while it runs the task
        for _ in range(600):
            if marker.exists() and marker.read_text():
                pid = int(marker.read_text())
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.05)

    with make_executor(backend="process", workers=2) as ex:
        pids = set(ex.pids)
        t = threading.Thread(target=killer)
        t.start()
        out = ex.map(executor_tasks.wait_to_be_killed, [(str(marker), "done")])
        t.join()
        assert out == ["done"]
        assert killed and killed[0] in pids and killed[0] not in ex.pids  # that worker was replaced
        assert ex.map(executor_tasks.square, [5]) == [25]


def test_a_task_whose_worker_always_dies_is_reported_by_name():
    with make_executor(backend="process", workers=2) as ex:
        with pytest.raises(WorkerLostError, match=r"^trajectory 7: its worker died on all 2 attempts"):
            ex.map(executor_tasks.kill_self, [None], names=["trajectory 7"])


def test_simulate_cloth_files_are_the_same_for_every_backend_and_worker_count(tmp_path):
    args = ["simulate", "cloth", "--trajectories", "3", "--steps", "8", "--seed", "5", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "serial"), "--backend", "serial"]) == 0
    assert main(args + ["--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    assert _files(tmp_path / "serial") == _files(tmp_path / "two")


def test_backend_ray_without_ray_gives_the_install_hint(tmp_path):
    # Ray made unimportable in a fresh interpreter (an import of it raises ImportError)
    code = ("import sys; sys.modules['ray'] = None\n"
            "from gpfactors.cli import main\n"
            f"sys.exit(main(['simulate', 'cloth', '--trajectories', '1', '--steps', '3', '--no-progress', "
            f"'--out', {str(tmp_path / 'out')!r}, '--backend', 'ray']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])})
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0] == ("gpfactors simulate: error: --backend: 'ray' needs Ray, which is not installed; "
                        'install it with: pip install "gpfactors[ray]"')
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------
# Ray: one local two-node cluster for the module
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    # the nodes' workers import gpfactors and the test tasks by name
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests")] + ([old] if old else []))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, log_to_driver=False)
    try:
        yield cluster
    finally:
        ray.shutdown()
        cluster.shutdown()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def test_ray_cluster_has_two_nodes_and_runs_tasks_on_both(ray_cluster):
    with make_executor(backend="ray", ray_address=ray_cluster.address) as ex:
        nodes = ex.map(executor_tasks.node_of, [1.0, 1.0])
        assert ex.map(executor_tasks.square, [1, 2, 3]) == [1, 4, 9]
    assert len(set(nodes)) == 2


def test_ray_gives_the_same_cloth_files_as_serial(ray_cluster, tmp_path):
    args = ["simulate", "cloth", "--trajectories", "3", "--steps", "8", "--seed", "5", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "serial"), "--backend", "serial"]) == 0
    assert main(args + ["--out", str(tmp_path / "ray"), "--backend", "ray", "--ray-address",
                        ray_cluster.address]) == 0
    assert _files(tmp_path / "serial") == _files(tmp_path / "ray")


def test_ray_gives_the_same_imitation_trial_log_as_serial(ray_cluster, tmp_path):
    from gpfactors.sim.demonstrations import make_demonstration
    from gpfactors.sim.joint_trajectory import save_joint_trajectory

    motion = save_joint_trajectory(tmp_path / "short_squat.json",
                                   make_demonstration("squat", seed=0, length=12).repetitions[0])
    logs = {}
    for name, extra in (("serial", ["--backend", "serial", "--workers", "0"]),
                        ("ray", ["--backend", "ray", "--ray-address", ray_cluster.address, "--workers", "2"])):
        assert main(["imitate", "--motion", str(motion), "--bootstrap", "2", "--trials", "1", "--no-progress",
                     "--json", str(tmp_path / f"{name}.json")] + extra) == 0
        logs[name] = _without_timings(json.loads((tmp_path / f"{name}.json").read_text()))
    assert len(logs["ray"]["trials"]) == 3
    assert logs["serial"] == logs["ray"]


def test_a_killed_ray_worker_has_its_task_retried_then_reported(ray_cluster, tmp_path):
    with make_executor(backend="ray") as ex:
        out = ex.map(executor_tasks.kill_self_once, [(str(tmp_path / "m0"), "a"), (str(tmp_path / "m1"), "b")])
        assert out == ["a", "b"]
        assert (tmp_path / "m0").exists() and (tmp_path / "m1").exists()  # each was killed once
        with pytest.raises(WorkerLostError, match=r"^trial 4: its worker died on all 2 attempts"):
            ex.map(executor_tasks.kill_self, [None], names=["trial 4"])


def _mocgpdm_fit(executor):
    from gpfactors.models.cloth.mixture_training import expert_arrays
    from gpfactors.models.cloth.mocgpdm import MoCGPDM
    from gpfactors.models.gp.threads import limited_threads
    from gpfactors.sim.swing_dataset import make_swing_dataset

    # one thread, as the workers use (thread counts change the last bits of torch's sums)
    trajs = make_swing_dataset(60, "large", 3, seed=1, n_steps=20, workers=1, progress=False)
    model = MoCGPDM(latent_dim=3, max_map_points=24, max_dyn_points=30, dyn_segment_length=8, seed=2)
    with limited_threads(1):
        report = model.fit(trajs, loops=2, adam_steps=4, gating_steps=4, executor=executor)
    return (expert_arrays(model.objective), model.gate_map, model.gate_dyn, model.z_map, model.z_dyn, report.losses,
            model.n_experts)


def _same_fit(a, b) -> bool:
    return (a[0].keys() == b[0].keys() and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])
            and all(np.array_equal(x, y) for x, y in zip(a[1:5], b[1:5])) and a[5] == b[5] and a[6] == b[6])


@pytest.fixture(scope="module")
def joint_fit():
    return _mocgpdm_fit(None)


def test_mocgpdm_expert_fits_as_process_tasks_give_the_same_model(joint_fit):
    assert joint_fit[6][0] >= 2  # several mapping experts: several tasks per fit
    assert _same_fit(joint_fit, _mocgpdm_fit(ExecutorOptions(backend="serial")))
    assert _same_fit(joint_fit, _mocgpdm_fit(ExecutorOptions(backend="process", workers=2)))


def test_mocgpdm_expert_fits_on_ray_give_the_same_model(ray_cluster, joint_fit):
    assert _same_fit(joint_fit, _mocgpdm_fit(ExecutorOptions(backend="ray")))
