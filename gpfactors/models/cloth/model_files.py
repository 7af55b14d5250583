"""The file layout of saved cloth models (``FORMAT_VERSION`` 1): one ``.npz``, torch-free to read.

Every file holds a JSON string ``meta_json`` with ``model_type``, ``format_version``,
``config`` (the constructor's options), ``frame`` (``kind``, ``node``, ``control_columns``),
``controls`` (``input_dim``, ``dropped``) and ``report``, and the arrays of the training
set: ``train_Y``, ``train_U``, ``lengths``, ``trajectory_indices``, ``frame/varying``,
``frame/constant``, ``controls/kept``, ``controls/mean``, ``controls/scale``. The saved
frame and control reduction are authoritative on load (not re-detected).

- ``"cgpdm"``: ``param/NAME`` for every parameter of the
  :class:`~gpfactors.models.cloth.cgpdm_objective.CGPDMObjective` (the latent points
  ``param/X`` among them), ``losses``, ``pca_variance_ratio``; ``report`` holds
  ``adam_steps``, ``lbfgs_evaluations``, ``seconds``, ``stop_reason``.
- ``"mocgpdm"``: ``X``, ``z_map``, ``z_dyn``, ``gate_map``, ``gate_dyn`` and
  ``map/J/NAME``, ``dyn/J/NAME`` for every entry of expert J's state dict; ``meta``
  also has ``n_experts`` and the whole report (or null).

:func:`gpfactors.models.cloth.model_io.load_model` reads any of them by ``model_type``.

Writes are atomic (:func:`gpfactors.files.atomic_write`: a failed or interrupted save
leaves the file it would replace as it was) and never hold pickles. Reads check the
whole file (:func:`gpfactors.files.read_npz`): a missing, truncated, corrupted or
foreign file, or one that lacks a part, is a :class:`~gpfactors.errors.BadFileError`
whose message is one line naming the file.

Checkpoints of an unfinished training are files of the same kind (the model in its best
state so far, report stop reason "unfinished"; ``load_model`` reads them) with a
``resume`` entry in ``meta`` and the arrays that resume it:

- ``"cgpdm"``: ``meta["resume"]`` holds ``schedule`` (the ``fit`` settings) and
  ``training``, the metadata of a :class:`~gpfactors.models.gp.training.TrainingState`
  whose arrays are ``resume/...`` (:func:`save_cgpdm_checkpoint`);
- ``"mocgpdm"``: the file is the run before its next loop; ``meta["resume"]`` holds
  ``schedule``, ``loop``, ``prev_loss``, ``rng_state`` and ``report``
  (:func:`save_mocgpdm_checkpoint`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from gpfactors.errors import BadFileError
from gpfactors.files import atomic_write, read_npz
from gpfactors.models.cloth.cgpdm_objective import CGPDMObjective
from gpfactors.models.cloth.cgpdm_training import TrainingReport
from gpfactors.models.cloth.controls import ControlReduction
from gpfactors.models.cloth.mixture_records import LoopRecord, MoCGPDMReport
from gpfactors.models.cloth.mixture_training import expert_arrays, restore_objective
from gpfactors.models.cloth.observation_frame import ObservationFrame
from gpfactors.models.cloth.trajectory_set import TrajectorySet

__all__ = ["FORMAT_VERSION", "read_saved_model", "write_saved_model", "file_error", "save_cgpdm", "load_cgpdm",
           "save_cgpdm_checkpoint", "read_checkpoint", "read_cgpdm_checkpoint", "save_mocgpdm", "load_mocgpdm",
           "save_mocgpdm_checkpoint", "read_mocgpdm_checkpoint", "check_resume_source"]

FORMAT_VERSION = 1
_OBJECTIVE_DATA = ("Y", "V", "prev", "curr", "nxt")  # CGPDMObjective buffers rebuilt from the training set


def read_saved_model(path, model_type: str | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """The metadata and arrays of a model file written by ``save``.

    Raises :class:`~gpfactors.errors.BadFileError` (a ValueError; one line naming
    ``path``) when the file is missing, a folder, not a ``.npz`` archive, truncated or
    corrupted, has no readable metadata, was written by a newer format, or (with
    ``model_type`` given) holds another kind of model.
    """
    arrays = read_npz(path, "gpfactors model file")
    if "meta_json" not in arrays:
        raise BadFileError(path, f"{path} is not a gpfactors model file (a .npz archive without its metadata, "
                                 f"meta_json)")
    try:
        meta = json.loads(str(arrays.pop("meta_json")))
    except (ValueError, TypeError) as exc:
        raise BadFileError(path, f"{path} has unreadable metadata ({exc}); not a valid gpfactors model file") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("model_type"), str):
        raise BadFileError(path, f"{path} has no model_type in its metadata; not a valid gpfactors model file")
    version = meta.get("format_version", 1)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise BadFileError(path, f"{path} was written in model file format {version!r}; this gpfactors reads "
                                 f"format {FORMAT_VERSION} and older")
    if model_type is not None and meta["model_type"] != model_type:
        raise BadFileError(path, f"{path} holds a {meta['model_type']!r} model, not {model_type!r}")
    return meta, arrays


def write_saved_model(path, meta: dict, arrays: dict[str, np.ndarray], json_default=None) -> Path:
    """Write ``meta`` (JSON) and ``arrays`` to ``path`` (parent folders created) atomically
    (:func:`gpfactors.files.atomic_write`: an interrupted or failed save leaves the file it
    would replace as it was); object arrays are refused (files never hold pickles).
    Returns the path."""
    path = Path(path)
    meta_json = np.array(json.dumps(meta, default=json_default))
    with atomic_write(path, "wb") as fh:  # a file handle keeps numpy from appending '.npz'
        np.savez(fh, allow_pickle=False, meta_json=meta_json, **arrays)
    return path


def file_error(path, model_type: str, exc: BaseException) -> BadFileError:
    """The :class:`~gpfactors.errors.BadFileError` for a model file whose metadata read but
    whose contents do not make a ``model_type`` model (a missing array, a wrong shape)."""
    detail = f"missing {exc}" if isinstance(exc, KeyError) else " ".join(str(exc).split())
    return BadFileError(path, f"{path} is not a valid {model_type} model file ({detail})")


def _data_arrays(data: TrajectorySet) -> dict[str, np.ndarray]:
    return {"train_Y": data.train_Y, "train_U": data.train_U, "lengths": data.lengths,
            "trajectory_indices": data.trajectory_indices}


def _frame_arrays(data: TrajectorySet) -> dict[str, np.ndarray]:
    return {"frame/varying": data.frame.varying, "frame/constant": data.frame.constant,
            "controls/kept": data.controls.kept, "controls/mean": data.controls.mean,
            "controls/scale": data.controls.scale}


def _data_meta(data: TrajectorySet) -> dict:
    frame, controls = data.frame, data.controls
    return {"frame": {"kind": frame.kind, "node": -1 if frame.node is None else frame.node,
                      "control_columns": list(frame.control_columns)},
            "controls": {"input_dim": controls.input_dim, "dropped": {str(k): v for k, v in controls.dropped.items()}}}


def _read_data(meta: dict, arrays: dict) -> TrajectorySet:
    f = meta["frame"]
    frame = ObservationFrame(f["kind"], None if f["node"] < 0 else f["node"], arrays["frame/varying"],
                             arrays["frame/constant"], f["control_columns"])
    controls = ControlReduction(meta["controls"]["input_dim"], arrays["controls/kept"], arrays["controls/mean"],
                                arrays["controls/scale"], {int(k): v for k, v in meta["controls"]["dropped"].items()})
    return TrajectorySet(arrays["train_Y"], arrays["train_U"], arrays["lengths"], arrays["trajectory_indices"],
                         frame, controls)


# ----------------------------------------------------------------------------------------
# CGPDM
# ----------------------------------------------------------------------------------------
def _cgpdm_file(model, data: TrajectorySet, params: dict[str, np.ndarray], report) -> tuple[dict, dict]:
    arrays = {f"param/{k}": v for k, v in params.items() if k not in _OBJECTIVE_DATA}
    arrays.update(_data_arrays(data))
    arrays.update({"losses": report.losses, "pca_variance_ratio": report.pca_variance_ratio})
    arrays.update(_frame_arrays(data))
    meta = {"model_type": model.model_type, "format_version": FORMAT_VERSION, "config": model._config(),
            **_data_meta(data),
            "report": {"adam_steps": report.adam_steps, "lbfgs_evaluations": report.lbfgs_evaluations,
                       "seconds": report.seconds, "stop_reason": report.stop_reason}}
    return meta, arrays


def save_cgpdm(model, path) -> Path:
    """Write a trained :class:`~gpfactors.models.cloth.cgpdm.CGPDM` to ``path`` (atomically)."""
    params = {k: v.detach().numpy().copy() for k, v in model.objective.state_dict().items()}
    return write_saved_model(path, *_cgpdm_file(model, model.data, params, model.report))


def save_cgpdm_checkpoint(model, data: TrajectorySet, objective, state, schedule: dict, report, path) -> Path:
    """Write a CGPDM training's checkpoint to ``path`` (atomically): a CGPDM file in the best
    state of ``state`` (a :class:`~gpfactors.models.gp.training.TrainingState` of
    ``objective``'s training; ``report`` its report so far), readable by
    :func:`load_cgpdm`, plus what resumes the training: ``meta["resume"]`` holds
    ``schedule`` (the training's settings) and the record's metadata, the arrays
    ``resume/...`` its arrays."""
    params = {k: v.detach().numpy().copy() for k, v in objective.state_dict().items()}
    for (name, _), best in zip(objective.named_parameters(), state.best_params):
        params[name] = np.asarray(best)
    meta, arrays = _cgpdm_file(model, data, params, report)
    record_meta, record_arrays = state.to_arrays()
    meta["resume"] = {"schedule": schedule, "training": record_meta}
    arrays.update({f"resume/{k}": v for k, v in record_arrays.items()})
    return write_saved_model(path, meta, arrays)


def read_checkpoint(path, model_type: str) -> tuple[dict, dict[str, np.ndarray]]:
    """The metadata and arrays of a ``model_type`` checkpoint file (a model file with a
    ``resume`` part); :class:`~gpfactors.errors.BadFileError` for a file that is not one
    (a finished model's file among them: nothing to resume)."""
    meta, arrays = read_saved_model(path, model_type)
    if not isinstance(meta.get("resume"), dict):
        raise BadFileError(path, f"{path} holds a finished model, not a resumable training state (nothing to "
                                 f"resume)")
    return meta, arrays


def read_cgpdm_checkpoint(path):
    """``(meta, arrays, state)`` of a file written by :func:`save_cgpdm_checkpoint`:
    ``state`` the :class:`~gpfactors.models.gp.training.TrainingState` that resumes it."""
    from gpfactors.models.gp.training import TrainingState

    meta, arrays = read_checkpoint(path, "cgpdm")
    try:
        state = TrainingState.from_arrays(meta["resume"]["training"],
                                          {k[len("resume/"):]: v for k, v in arrays.items() if k.startswith("resume/")})
        meta["resume"]["schedule"]
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise file_error(path, "cgpdm checkpoint", exc) from None
    return meta, arrays, state


def load_cgpdm(cls, path):
    """Read a CGPDM file into a new ``cls`` (CGPDM or a subclass): its training set,
    objective (latent points and hyperparameters), report and predictors.
    :class:`~gpfactors.errors.BadFileError` for a file that is not a valid CGPDM file."""
    meta, arrays = read_saved_model(path, cls.model_type)
    try:
        return _load_cgpdm(cls, meta, arrays)
    except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
        raise file_error(path, cls.model_type, exc) from None


def _load_cgpdm(cls, meta: dict, arrays: dict):
    model = cls(**meta["config"])
    data = _read_data(meta, arrays)
    objective = CGPDMObjective(data.Yn, data.V, arrays["param/X"], data.prev, data.curr, data.nxt,
                               linear_term=model.linear_term, noise_floor=model.noise_floor)
    state = objective.state_dict()
    for k in list(state):
        if f"param/{k}" in arrays:
            state[k] = torch.as_tensor(arrays[f"param/{k}"], dtype=state[k].dtype)
    objective.load_state_dict(state)
    r = meta["report"]
    report = TrainingReport(arrays["losses"], r["adam_steps"], r["lbfgs_evaluations"], r["seconds"], r["stop_reason"],
                            arrays["pca_variance_ratio"], data.controls.report(), data.frame.kind)
    model.install(data, objective, report)
    return model


# ----------------------------------------------------------------------------------------
# MoCGPDM
# ----------------------------------------------------------------------------------------
def _mocgpdm_file(model, data: TrajectorySet, X, z_map, z_dyn, gate_map, gate_dyn, n_experts, experts: dict,
                  report: dict | None) -> tuple[dict, dict]:
    arrays = _data_arrays(data)
    arrays.update({"X": X, "z_map": z_map, "z_dyn": z_dyn, "gate_map": gate_map, "gate_dyn": gate_dyn})
    arrays.update(_frame_arrays(data))
    arrays.update(experts)
    meta = {"model_type": model.model_type, "format_version": FORMAT_VERSION, "config": model._config(),
            **_data_meta(data), "n_experts": [int(n) for n in n_experts], "report": report}
    return meta, arrays


def save_mocgpdm(model, path) -> Path:
    """Write a trained :class:`~gpfactors.models.cloth.mocgpdm.MoCGPDM` to ``path`` (atomically)."""
    objective = model.objective
    meta, arrays = _mocgpdm_file(model, model.data, model.X, objective.z_map, objective.z_dyn, model.gate_map,
                                 model.gate_dyn, model.n_experts, expert_arrays(objective),
                                 model.report.to_dict() if model.report is not None else None)
    return write_saved_model(path, meta, arrays, json_default=float)


def save_mocgpdm_checkpoint(model, data: TrajectorySet, record, schedule: dict, path) -> Path:
    """Write a MoCGPDM training's checkpoint to ``path`` (atomically): a MoCGPDM file of the
    run at ``record`` (a :class:`~gpfactors.models.cloth.mixture_records.LoopRecord`;
    its report's stop reason "unfinished"), readable by :func:`load_mocgpdm`, plus what
    resumes the run: ``meta["resume"]`` holds ``schedule``, the loop, the previous loss
    and the random generator's state."""
    report = dict(record.report, stop_reason="unfinished")
    meta, arrays = _mocgpdm_file(model, data, record.X, record.z_map, record.z_dyn, record.gate_map, record.gate_dyn,
                                 record.n_experts, record.experts, report)
    meta["resume"] = {"schedule": schedule, "loop": record.loop, "prev_loss": record.prev_loss,
                      "rng_state": record.rng_state, "report": record.report}
    return write_saved_model(path, meta, arrays, json_default=float)


def read_mocgpdm_checkpoint(path):
    """``(meta, arrays, record)`` of a file written by :func:`save_mocgpdm_checkpoint`:
    ``record`` the :class:`~gpfactors.models.cloth.mixture_records.LoopRecord` that resumes it."""
    meta, arrays = read_checkpoint(path, "mocgpdm")
    try:
        r = meta["resume"]
        r["schedule"]
        record = LoopRecord(int(r["loop"]), r["prev_loss"], r["rng_state"], arrays["X"], arrays["z_map"],
                            arrays["z_dyn"], arrays["gate_map"], arrays["gate_dyn"], tuple(meta["n_experts"]),
                            {k: v for k, v in arrays.items() if k.startswith(("map/", "dyn/"))}, dict(r["report"]))
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise file_error(path, "mocgpdm", exc) from None
    return meta, arrays, record


def load_mocgpdm(cls, path):
    """Read a MoCGPDM file into a new ``cls``: training set, latent points, experts,
    assignments, gates, report and predictors. Files without ``dyn_segment_length`` or
    ``min_gate`` in their config load as whole-trajectory experts with ``min_gate=1e-4``
    (how such models were trained and predicted). :class:`~gpfactors.errors.BadFileError`
    for a file that is not a valid MoCGPDM file."""
    meta, arrays = read_saved_model(path, cls.model_type)
    try:
        return _load_mocgpdm(cls, meta, arrays)
    except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
        raise file_error(path, cls.model_type, exc) from None


def _load_mocgpdm(cls, meta: dict, arrays: dict):
    config = dict(meta["config"])
    config.setdefault("dyn_segment_length", None)
    config.setdefault("min_gate", 1e-4)
    model = cls(**config)
    data = _read_data(meta, arrays)
    objective = restore_objective(model, data, arrays["X"], meta["n_experts"], arrays["z_map"], arrays["z_dyn"],
                                  {k: v for k, v in arrays.items() if k.startswith(("map/", "dyn/"))})
    r = meta.get("report")
    model.install(data, objective, arrays["gate_map"], arrays["gate_dyn"], MoCGPDMReport(**r) if r else None)
    return model


def check_resume_source(path, meta: dict, arrays: dict, config: dict, schedule: dict, data: TrajectorySet) -> None:
    """Refuse to resume from the checkpoint ``path`` unless it was made with these model
    options (``config``), training ``schedule`` and training ``data``: a ValueError naming
    the first setting or array that differs."""
    label = f"resume: {str(path)!r} was made with"
    saved_config = dict(meta["config"])
    for name, value in config.items():
        if saved_config.get(name) != value:
            raise ValueError(f"{label} {name}={saved_config.get(name)!r}, not {value!r}")
    for name, value in schedule.items():
        saved = meta["resume"]["schedule"].get(name)
        if saved != value:
            raise ValueError(f"{label} {name}={saved!r}, not {value!r}")
    for name in ("trajectory_indices", "lengths", "train_Y", "train_U"):
        saved, now = arrays.get(name), getattr(data, name)
        if saved is None or saved.shape != now.shape or not np.array_equal(saved, now):
            what = "trajectories" if name in ("lengths", "trajectory_indices") else "training data"
            raise ValueError(f"{label} other {what} ({name} differs)")
