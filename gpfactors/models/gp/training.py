r"""The one training loop of the package: minimise a torch loss in stages, keeping the best
finite state.

A model hands over a closure computing its loss and the tensors to train; the stages say
which optimiser runs on which of them, in order::

    from gpfactors.models.gp.training import AdamStage, LBFGSStage, minimize

    result = minimize(model.loss, params, [
        AdamStage(steps=200, lr=0.01, params=hyper),           # Adam on a subset
        LBFGSStage(max_iter=100, max_eval=135, tolerance_change=1e-9,
                   relative_tolerance=True, history_size=30),   # then L-BFGS on it
        AdamStage(steps=50, lr=0.002, name="joint"),            # then Adam on all of params
    ], callback=lambda ev: print(ev.stage, ev.count, ev.loss))

API
---
``minimize(loss_fn, params, stages, *, initial_loss=None, callback=None,
stop_on=(NumericalError,), name="loss") -> TrainingResult``

- ``loss_fn() -> scalar tensor``: the loss at the current values of ``params``, built
  fresh on each call (the loop calls ``backward`` on it).
- ``params``: the tensors whose values the loop tracks (leaf float tensors): the best
  state is a copy of all of them, and all of them are restored at the end.
- ``stages``: :class:`AdamStage` and :class:`LBFGSStage`, run in order; each trains
  ``stage.params`` (a subset of ``params``, default all of them). While a stage runs, the
  tracked tensors outside it have ``requires_grad`` False; every flag is restored at the
  end. A stage with 0 steps / iterations is skipped (no evaluation).
- ``initial_loss``: the loss at the starting values if the caller has computed it
  (callers that word their own error for a bad start pass it); otherwise the loop
  evaluates ``loss_fn()`` under ``torch.no_grad()``. A non-finite initial loss raises
  :class:`~gpfactors.errors.NumericalError` (an exception of ``loss_fn`` propagates).
- ``callback(Evaluation)``: called after every gradient evaluation, once the best state
  has been updated (see :class:`Evaluation`; progress bars read ``stage``,
  ``iteration`` and ``loss`` from it).
- ``stop_on``: exception types of ``loss_fn`` that mean "numerical trouble": training
  stops instead of propagating them.

Evaluation order (the bookkeeping callers rely on for reproducible numbers):

1. the initial loss counts as the first best state;
2. each gradient evaluation sets every tracked ``grad`` to None, calls ``loss_fn()``,
   checks the loss is finite, calls ``backward()``, checks the stage's gradients are
   finite, appends the loss to ``losses``, replaces the best state if the loss is
   strictly lower, then calls ``callback``;
3. Adam: for each of ``steps`` steps, one evaluation; with ``tol`` set, the stage stops
   ("converged", before stepping) when ``|previous - loss| <= tol * max(1, |loss|)``
   (from the second evaluation on); then ``optimizer.step()`` and a check that the
   stage's parameters are finite. ``final_evaluation=True``: when the stage ends (also
   on numerical trouble), the loss at the values it leaves is evaluated under
   ``no_grad`` and offered to the best state if finite (stored in
   ``StageResult.final_loss``, not in ``losses``);
4. L-BFGS: one ``torch.optim.LBFGS.step`` with the stage's settings, each closure call one
   evaluation; it ends "max_eval" if the evaluation budget is spent, else "converged" if
   it stopped before ``max_iter`` iterations, else "max_iter". ``relative_tolerance``
   multiplies ``tolerance_change`` by ``max(1, |last loss|)`` (the last loss evaluated
   before the stage);
5. ``restore_best`` (default: L-BFGS yes, Adam no): a stage that ends normally leaves the
   best state so far in place for the next stage (a line search may end above it);
6. numerical trouble (an exception in ``stop_on``, a non-finite loss, gradient or
   parameter) stops all stages with ``stop_reason = "numerical: ..."``;
7. at the end (also on any exception) the best state is copied back into ``params``,
   the ``requires_grad`` flags are restored and every ``grad`` is None.

Checkpoints and resume (``checkpoint_every``, ``checkpoint``, ``resume``; all off by
default, and then nothing below happens):

- with ``checkpoint_every=N`` the run is *resumable*: at every point where it can later
  restart exactly (the start of each stage, after each Adam step, and every N L-BFGS
  iterations) it records a :class:`TrainingState`: the parameters, the best state, the
  losses, the finished stages' results and the running stage's optimiser state (Adam's
  moments and step counts; L-BFGS's history, direction, step, counters). L-BFGS then
  runs as one ``torch.optim.LBFGS.step`` per N iterations, carrying torch's state from
  one to the next and applying between them the stopping tests torch applies between
  iterations, so that the evaluations, their order and the numbers are those of one
  uninterrupted step (the point reached is evaluated once more at each block's start,
  which is not an evaluation of the record: not in ``losses``, not counted, no
  ``callback``). Blocks need the strong-Wolfe line search; an L-BFGS stage without one
  restarts from its beginning;
- ``checkpoint(state)`` is called with the record every N Adam steps and every N L-BFGS
  iterations of a stage;
- a ``KeyboardInterrupt`` (Ctrl-C) ends the run like any exception, in the best state
  seen (7. below), and is raised again as :class:`~gpfactors.errors.TrainingInterrupted`
  whose ``state`` is the last record (None without ``checkpoint_every``) and ``result``
  the :class:`TrainingResult` so far (stop reason "interrupted"; the stage that was
  running is not in ``stages``);
- ``resume=state`` continues a run from a record of a run with the same stages (kinds,
  names and budgets) and parameter shapes; given the same ``loss_fn`` it makes the same
  evaluations with the same numbers as the run would have made had it not stopped.
  :meth:`TrainingState.to_arrays` / :meth:`TrainingState.from_arrays` turn a record into
  JSON-able metadata and arrays for a file and back.

:class:`TrainingResult` holds ``losses`` (the initial loss, then one per gradient
evaluation), ``best_loss``, ``stop_reason`` (the numerical reason if training stopped,
else the last stage's reason, "max_iter" when there is none) and one
:class:`StageResult` per stage (name, evaluations, iterations, stop reason).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch

from gpfactors.errors import NumericalError, TrainingInterrupted
from gpfactors.models.gp.optimizer_state import adam_record, lbfgs_record, load_adam, load_lbfgs, to_numpy
from gpfactors.models.gp.training_stages import (AdamStage, Evaluation, LBFGSStage, StageResult, TrainingResult,
                                                 TrainingState, _check_count)

__all__ = ["AdamStage", "LBFGSStage", "Evaluation", "StageResult", "TrainingResult", "TrainingState", "minimize"]


def _signature(stages, params) -> tuple:
    kinds = tuple(("adam" if isinstance(s, AdamStage) else "lbfgs", s.name, s.budget) for s in stages)
    return kinds + tuple(tuple(int(n) for n in p.shape) for p in params)


class _Converged(Exception):
    """An L-BFGS block's re-evaluation found torch's loss-change test met (internal)."""


class _Stop(Exception):
    """Numerical trouble inside a stage: ends all stages (internal to this module)."""


class _Run:
    """State of one :func:`minimize` call: the tracked tensors, the loss history, the best
    state and, when the run is resumable, its last :class:`TrainingState`."""

    def __init__(self, loss_fn, params, initial_loss, callback, stop_on, every=None, checkpoint=None,
                 signature=()):
        self.loss_fn = loss_fn
        self.params = params
        self.callback = callback
        self.stop_on = stop_on
        self.losses = [initial_loss]
        self.best_loss = initial_loss
        self.best_state = [p.detach().clone() for p in params]
        self.every = every
        self.checkpoint = checkpoint
        self.signature = signature
        self.finished: list[StageResult] = []
        self.latest: TrainingState | None = None

    def offer(self, value: float) -> None:
        if value < self.best_loss:
            self.best_loss = value
            self.best_state = [p.detach().clone() for p in self.params]

    def restore_best(self) -> None:
        with torch.no_grad():
            for p, v in zip(self.params, self.best_state):
                p.copy_(v)

    # -- resumable records ----------------------------------------------------------------
    @property
    def resumable(self) -> bool:
        return self.every is not None

    def record(self, stage_index: int, iteration: int, evaluations: int, optimizer: dict | None = None,
               periodic: bool = False) -> None:
        """Keep a :class:`TrainingState` of this point; hand it to ``checkpoint`` when ``periodic``."""
        if not self.resumable:
            return
        self.latest = TrainingState(
            int(stage_index), int(iteration), int(evaluations), tuple(to_numpy(p) for p in self.params),
            tuple(b.detach().numpy() for b in self.best_state), float(self.best_loss), np.array(self.losses),
            tuple(self.finished), optimizer or {}, self.signature)
        if periodic and self.checkpoint is not None:
            self.checkpoint(self.latest)

    def restore(self, state: TrainingState) -> None:
        """Take the parameters, best state, losses and finished stages of ``state``."""
        with torch.no_grad():
            for p, v in zip(self.params, state.params):
                p.copy_(torch.as_tensor(v, dtype=p.dtype))
        self.best_state = [torch.as_tensor(np.array(b), dtype=p.dtype) for p, b in zip(self.params, state.best_params)]
        self.best_loss = float(state.best_loss)
        self.losses = [float(v) for v in state.losses]
        self.finished = list(state.finished)

    # -- evaluations ----------------------------------------------------------------------
    def evaluate(self, stage: str, stage_index: int, stage_params, counter: list, iteration: int,
                 record: bool = True) -> torch.Tensor:
        for p in self.params:
            p.grad = None
        try:
            loss = self.loss_fn()
        except self.stop_on as exc:
            raise _Stop(str(exc)) from exc
        if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
            raise ValueError(f"loss_fn: expected a scalar tensor, got {type(loss).__name__}")
        if not bool(torch.isfinite(loss.detach())):
            raise _Stop(f"non-finite loss ({float(loss.detach())}) during {stage}")
        loss.backward()
        for p in stage_params:
            if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
                raise _Stop(f"non-finite gradient during {stage}")
        if not record:
            return loss
        value = float(loss.detach())
        self.losses.append(value)
        self.offer(value)
        counter[0] += 1
        if self.callback is not None:
            self.callback(Evaluation(stage, stage_index, counter[0], len(self.losses) - 1, int(iteration), value))
        return loss

    def final_loss(self) -> float:
        with torch.no_grad():
            try:
                value = float(self.loss_fn())
            except self.stop_on:
                return math.inf
        if not math.isfinite(value):
            return math.inf
        self.offer(value)
        return value

    # -- stages ---------------------------------------------------------------------------
    def adam(self, stage: AdamStage, index: int, stage_params, counter: list, progress: list,
             resume: dict | None = None) -> str:
        opt = torch.optim.Adam(stage_params, lr=float(stage.lr))
        tol = None if stage.tol is None else float(stage.tol)
        previous, start = None, 0
        if resume:
            previous = load_adam(opt, stage_params, resume)
            start = progress[0]
        for it in range(start, int(stage.steps)):
            self.evaluate(stage.name, index, stage_params, counter, it)
            value = self.losses[-1]
            if tol is not None and previous is not None and abs(previous - value) <= tol * max(1.0, abs(value)):
                return "converged"
            previous = value
            opt.step()
            progress[0] = it + 1
            if not all(bool(torch.isfinite(p).all()) for p in stage_params):
                raise _Stop(f"non-finite parameters after an Adam step during {stage.name}")
            if self.resumable:
                self.record(index, it + 1, counter[0], adam_record(opt, stage_params, previous),
                            periodic=(it + 1) % self.every == 0)
        return "max_iter"

    def lbfgs(self, stage: LBFGSStage, index: int, stage_params, counter: list, progress: list,
              resume: dict | None = None) -> str:
        max_iter = int(stage.max_iter)
        max_eval = int(stage.max_eval) if stage.max_eval is not None else max_iter * 5 // 4
        if resume:
            tol_change = float(resume["meta"]["tol_change"])
        else:
            tol_change = float(stage.tolerance_change)
            if stage.relative_tolerance:
                tol_change *= max(1.0, abs(self.losses[-1]))
        # resumable runs step in blocks of `every` iterations (see the module docstring)
        block = max_iter
        if self.resumable and stage.line_search_fn == "strong_wolfe":
            block = max(1, min(int(self.every), max_iter))
        opt = torch.optim.LBFGS(stage_params, lr=float(stage.lr), max_iter=block, max_eval=max_eval,
                                tolerance_grad=float(stage.tolerance_grad), tolerance_change=tol_change,
                                history_size=int(stage.history_size), line_search_fn=stage.line_search_fn)
        state = opt.state[stage_params[0]]  # torch keeps n_iter / func_evals on the first parameter
        continuing = False
        if resume:
            load_lbfgs(state, resume)
            continuing = True
        again = [False]  # the next closure call re-evaluates the point a block ended at
        last_iteration = [int(state.get("n_iter", 0))]  # n_iter at the last recorded evaluation

        def closure():
            progress[0] = int(state.get("n_iter", 0))
            if again[0]:
                again[0] = False
                loss = self.evaluate(stage.name, index, stage_params, counter, progress[0], record=False)
                if abs(float(loss.detach()) - state["prev_loss"]) < tol_change:  # torch's last test of an iteration
                    raise _Converged
                return loss.detach()
            last_iteration[0] = progress[0]
            return self.evaluate(stage.name, index, stage_params, counter, progress[0]).detach()

        while True:
            group = opt.param_groups[0]
            if continuing:
                group["max_iter"] = min(block, max_iter - int(state["n_iter"]))
                group["max_eval"] = max_eval - counter[0] + 1  # the re-evaluation counts in torch's budget
                again[0] = True
            before = int(state.get("n_iter", 0))
            try:
                opt.step(closure)
            except _Converged:
                break
            if continuing:
                state["func_evals"] -= 1  # the re-evaluation is not one of the stage's evaluations
            n_iter = int(state.get("n_iter", 0))
            # torch ended the step before its block did (a tolerance, the budget, a zero gradient),
            # or its last iteration stopped before the line search: the stage is over
            if n_iter - before < group["max_iter"] or last_iteration[0] != n_iter:
                break
            # the tests torch makes after an iteration that is not its last (the loss change is
            # tested on the re-evaluation, the gradient by torch at the next step's start)
            if n_iter >= max_iter or counter[0] >= max_eval:
                break
            if bool(state["d"].mul(state["t"]).abs().max() <= tol_change):
                break
            continuing = True
            progress[0] = n_iter
            self.record(index, n_iter, counter[0], lbfgs_record(state, tol_change, counter[0]), periodic=True)
        progress[0] = int(state.get("n_iter", 0))
        if state.get("func_evals", 0) >= max_eval:
            return "max_eval"
        if state.get("n_iter", 0) < max_iter:
            return "converged"
        return "max_iter"


def _check_params(params) -> list:
    params = list(params)
    if not params:
        raise ValueError("params: expected at least one tensor to train")
    for i, p in enumerate(params):
        if not isinstance(p, torch.Tensor) or not p.is_floating_point():
            raise ValueError(f"params[{i}]: expected a floating-point torch.Tensor, got {type(p).__name__}")
        if not p.is_leaf:
            raise ValueError(f"params[{i}]: expected a leaf tensor (a parameter), got a computed one")
    return params


def minimize(loss_fn: Callable[[], torch.Tensor], params: Sequence[torch.Tensor], stages: Sequence,
             *, initial_loss: float | None = None, callback: Callable[[Evaluation], None] | None = None,
             stop_on: tuple = (NumericalError,), name: str = "loss", checkpoint_every: int | None = None,
             checkpoint: Callable[[TrainingState], None] | None = None,
             resume: TrainingState | None = None) -> TrainingResult:
    """Run ``stages`` on ``loss_fn`` over ``params`` and leave ``params`` in the best finite
    state seen (see the module docstring for the exact order of evaluations).

    Parameters
    ----------
    loss_fn : callable () -> scalar tensor
    params : sequence of leaf float tensors
        Everything the best state covers (restored at the end).
    stages : sequence of AdamStage / LBFGSStage
    initial_loss : float, optional
        The loss at the starting values (default: ``loss_fn()`` under ``no_grad``; not
        used with ``resume``).
    callback : callable(Evaluation), optional
    stop_on : tuple of exception types
        Exceptions of ``loss_fn`` that stop training as numerical trouble.
    name : str
        Names the loss in the error for a non-finite initial loss.
    checkpoint_every : int >= 1, optional
        Make the run resumable, with a record every this many Adam steps / L-BFGS
        iterations (see "Checkpoints and resume" in the module docstring).
    checkpoint : callable(TrainingState), optional
        Called with each of those records (needs ``checkpoint_every``).
    resume : TrainingState, optional
        Continue the run recorded there (same stages and parameter shapes).

    Returns
    -------
    TrainingResult

    Raises
    ------
    NumericalError
        If the initial loss is not finite.
    TrainingInterrupted
        On a KeyboardInterrupt (``params`` in the best state; ``state`` the last record).
    ValueError
        On bad arguments (empty ``params``, a stage parameter not in ``params``, an unknown
        stage type, a ``loss_fn`` that does not return a scalar tensor, a ``resume`` record
        of other stages or shapes).
    """
    params = _check_params(params)
    stages = list(stages)
    stage_params = []
    for i, stage in enumerate(stages):
        if not isinstance(stage, (AdamStage, LBFGSStage)):
            raise ValueError(f"stages[{i}]: expected an AdamStage or LBFGSStage, got {type(stage).__name__}")
        sp = params if stage.params is None else list(stage.params)
        if not sp:
            raise ValueError(f"stages[{i}].params: expected at least one tensor")
        for p in sp:
            if not any(p is q for q in params):
                raise ValueError(f"stages[{i}].params: every tensor must be one of params")
        stage_params.append(sp)
    if not isinstance(stop_on, tuple):
        stop_on = tuple(stop_on)
    if checkpoint_every is not None:
        checkpoint_every = _check_count(checkpoint_every, "checkpoint_every")
        if checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: expected a positive integer, got {checkpoint_every!r}")
    elif checkpoint is not None:
        raise ValueError("checkpoint: needs checkpoint_every (how often to call it)")
    signature = _signature(stages, params)
    if resume is not None:
        _check_resume(resume, signature)
        initial_loss = float(resume.losses[0])
    elif initial_loss is None:
        with torch.no_grad():
            initial_loss = float(loss_fn())
    initial_loss = float(initial_loss)
    if not math.isfinite(initial_loss):
        raise NumericalError(f"{name} is not finite at the initial parameters ({initial_loss})")

    run = _Run(loss_fn, params, initial_loss, callback, stop_on, checkpoint_every, checkpoint, signature)
    first = 0
    if resume is not None:
        run.restore(resume)
        first = resume.stage
    results = run.finished
    flags = [p.requires_grad for p in params]
    stop_reason = results[-1].stop_reason if results else "max_iter"
    interrupted = None
    try:
        for i, (stage, sp) in enumerate(zip(stages, stage_params)):
            if i < first:
                continue
            state_of_stage = resume.optimizer if (resume is not None and i == first) else None
            if not state_of_stage:
                run.record(i, 0, 0)
            if stage.budget == 0:
                results.append(StageResult(stage.name, 0, 0, "max_iter", None))
                stop_reason = "max_iter"
                continue
            for p in params:
                p.requires_grad_(any(p is q for q in sp))
            counter, progress = [0], [0]
            if state_of_stage:
                counter, progress = [resume.evaluations], [resume.iteration]
            runner = run.adam if isinstance(stage, AdamStage) else run.lbfgs
            try:
                reason = runner(stage, i, sp, counter, progress, resume=state_of_stage or None)
            except _Stop as exc:
                final = run.final_loss() if getattr(stage, "final_evaluation", False) else None
                results.append(StageResult(stage.name, counter[0], progress[0], f"numerical: {exc}", final))
                raise
            final = run.final_loss() if getattr(stage, "final_evaluation", False) else None
            results.append(StageResult(stage.name, counter[0], progress[0], reason, final))
            stop_reason = reason
            if stage.restore_best:
                run.restore_best()
    except _Stop as exc:
        stop_reason = f"numerical: {exc}"
    except KeyboardInterrupt as exc:
        where = run.latest.describe([s.name for s in stages]) if run.latest is not None else None
        message = (f"interrupted; {name} {run.best_loss:.6g} (the best so far) kept"
                   + (f"; resumable from {where}" if where else ""))
        interrupted = TrainingInterrupted(message, state=run.latest)
        interrupted.__cause__ = exc
        stop_reason = "interrupted"
    finally:
        run.restore_best()
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)
            p.grad = None
    result = TrainingResult(np.array(run.losses), float(run.best_loss), stop_reason, tuple(results))
    if interrupted is not None:
        interrupted.result = result
        raise interrupted
    return result


def _check_resume(state, signature) -> None:
    if not isinstance(state, TrainingState):
        raise ValueError(f"resume: expected a TrainingState, got {type(state).__name__}")
    if tuple(state.signature) != tuple(signature):
        raise ValueError(f"resume: the record is of a run with other stages or parameter shapes "
                         f"({list(state.signature)}, this run: {list(signature)})")
