"""GP dynamics factor: the next state given inputs under a trained GP predictor."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from gpfactors.factors.base import BatchedFactor, as_generator, key_name, with_control
from gpfactors.factors.validation import as_key, as_vector, check_prediction, check_predictor, distinct_keys


class GPDynamicsFactor(BatchedFactor):
    r"""``x_next ~ N(x_base + mean(z), diag(var(z)))`` with ``z = [inputs..., control]``.

    The GP input ``z: (q,)`` concatenates the values of the ``inputs`` keys, in order,
    followed by an optional fixed ``control`` vector (a known control ``u_t``). With a
    ``base`` key the GP predicts the *change* of the state (delta target,
    ``x_next = x_base + mean``); without one it predicts ``x_next`` itself.

    Residual (whitened, ``D = predictor.output_dim``)::

        r(z) = (x_next - x_base - mean(z)) / sqrt(var(z))          r: (D,)

    so ``error = 0.5 ||r||^2`` and ``log_potential = -error``. The Gaussian normaliser
    ``-0.5 * sum(log(2 pi var(z)))`` is *omitted* there: gtsam errors are least-squares
    terms, so MAP with this factor minimises the Mahalanobis term only (its Jacobians
    do include ``d var / d z``, the variance's dependence on the inputs). The factor
    declares that normaliser (``has_log_normalizer``, :meth:`residual_and_log_normalizer`),
    so :meth:`log_density` is the full log predictive density, which NBP's messages
    weight with.

    Parameters
    ----------
    predictor : GPPredictor
        Trained model, ``input_dim = sum(input_dims) + len(control)``,
        ``output_dim = D``.
    target : int
        Key of ``x_next``, a ``(D,)`` vector.
    inputs : sequence of int
        Keys whose values form the GP input, in order (e.g. ``[x_{t-1}, x_t]`` for
        CGPDM, ``[s_t, a_t]`` for the imitation DBN).
    input_dims : sequence of int, optional
        Dimension of each input key; default ``D`` for every key.
    control : (u,) array, optional
        Fixed vector appended to the GP input (a known control).
    base : int, optional
        Key of ``x_base`` (``D``-vector) for a delta target, typically one of ``inputs``.

    Use :meth:`second_order` for the CGPDM case ``x_{t+1} | x_{t-1}, x_t, u_t``.
    """

    has_log_normalizer = True

    def __init__(
        self,
        predictor,
        target: int,
        inputs: Sequence[int],
        *,
        input_dims: Sequence[int] | None = None,
        control=None,
        base: int | None = None,
    ):
        q, D = check_predictor("predictor", predictor)
        target = as_key("target", target)
        inputs = [as_key("inputs", k) for k in inputs]
        if not inputs:
            raise ValueError("inputs must name at least one key")
        distinct_keys("inputs", inputs)
        if target in inputs:
            raise ValueError(f"target {key_name(target)} must not be one of the inputs")
        if input_dims is None:
            input_dims = [D] * len(inputs)
        input_dims = [int(d) for d in input_dims]
        if len(input_dims) != len(inputs) or any(d < 1 for d in input_dims):
            raise ValueError(f"input_dims must give one positive dimension per input key, got {input_dims}")
        control = np.zeros(0) if control is None else as_vector("control", control)
        if sum(input_dims) + control.shape[0] != q:
            raise ValueError(
                f"inputs (dims {input_dims}) plus control ({control.shape[0]},) give a GP input of "
                f"{sum(input_dims) + control.shape[0]}, but predictor.input_dim is {q}"
            )
        if base is not None:
            base = as_key("base", base)
            if base == target:
                raise ValueError(f"base {key_name(base)} must differ from target")
            if base in inputs and input_dims[inputs.index(base)] != D:
                raise ValueError(f"base {key_name(base)} must have the output dimension {D}")
        keys = [target, *inputs]
        dims = [D, *input_dims]
        if base is not None and base not in inputs:
            keys.append(base)
            dims.append(D)
        super().__init__(keys, dims, D)
        self.predictor = predictor
        self.target = target
        self.inputs = tuple(inputs)
        self.input_dims = tuple(input_dims)
        self.control = control
        self.base = base
        self.sample_targets = (target,)
        # column slice of each input key inside z
        stops = np.cumsum(input_dims)
        self._slices = [slice(int(s - d), int(s)) for s, d in zip(stops, input_dims)]
        self._base_index = None if base is None else keys.index(base)
        self._rows = {"control": control[None]}

    @classmethod
    def second_order(cls, predictor, x_prev: int, x_curr: int, x_next: int, control=None) -> "GPDynamicsFactor":
        """CGPDM dynamics ``x_{t+1} = x_t + mean([x_{t-1}, x_t, u_t]) + noise``.

        ``control: (u,)`` is the known control ``u_t`` (omit for an autonomous model).
        """
        return cls(predictor, x_next, [x_prev, x_curr], control=control, base=x_curr)

    # ---- math ---------------------------------------------------------------------
    def gp_inputs(self, batch: Mapping[int, np.ndarray], control: np.ndarray | None = None) -> np.ndarray:
        """The GP inputs ``Z: (S, q)`` of a (validated) batch (``control: (S or 1, u)``,
        default this factor's)."""
        return with_control([batch[k] for k in self.inputs], self.control[None] if control is None else control)

    def stack_key(self):
        return (id(self.predictor), self.input_dims, self.control.shape[0], self._base_index)

    def stack_rows(self):
        return {"control": self.control}

    def residual(self, batch, jacobians=False):
        return self.residual_rows(batch, self._rows, jacobians)

    def residual_and_log_normalizer(self, batch) -> tuple[np.ndarray, np.ndarray]:
        """``r: (S, D)`` and the Gaussian normaliser ``-0.5 sum_d log(2 pi var_d(z)): (S,)``
        from one predictor call (``batch`` as for ``residual``, not re-validated)."""
        Z = self.gp_inputs(batch, self._rows["control"])
        mean, var = self.predictor.mean_var(Z)
        check_prediction(type(self).__name__, mean, var, (Z.shape[0], self.residual_dim))
        err = batch[self.target] - mean
        if self.base is not None:
            err = err - batch[self.base]
        return err / np.sqrt(var), -0.5 * np.log(2.0 * np.pi * var).sum(1)

    def proposal_residual(self, batch):
        """Residual ``r: (S, D)`` and *proposal* Jacobians (one ``(S, D, dim_k)`` per key).

        The Jacobians leave out the input dependence of the variance,
        ``dr/dz ~ -dmean / sd``: exact wherever ``r = 0`` (the ``dvar`` term is
        proportional to ``r``), and they skip the variance derivative (the predictor's
        ``mean_var_mean_jacobian`` where it has one). For Gauss-Newton proposals whose
        draws are importance-corrected (NBP messages), never for MAP.
        """
        return self._gp_residual(batch, self._rows, True, variance_jacobian=False)

    def residual_rows(self, batch, rows, jacobians=False):
        return self._gp_residual(batch, rows, jacobians)

    def _gp_residual(self, batch, rows, jacobians, variance_jacobian=True):
        Z = self.gp_inputs(batch, rows["control"])
        S, D = Z.shape[0], self.residual_dim
        dvar = None
        if jacobians and variance_jacobian:
            mean, var, dmean, dvar = self.predictor.mean_var_jacobian(Z)
        elif jacobians:
            fast = getattr(self.predictor, "mean_var_mean_jacobian", None)
            if fast is not None:
                mean, var, dmean = fast(Z)
            else:
                mean, var, dmean, _ = self.predictor.mean_var_jacobian(Z)
        else:
            mean, var = self.predictor.mean_var(Z)
        check_prediction(type(self).__name__, mean, var, (S, D))
        err = batch[self.target] - mean
        if self.base is not None:
            err = err - batch[self.base]
        inv_sd = 1.0 / np.sqrt(var)
        r = err * inv_sd
        if not jacobians:
            return r, None
        # dr/dz = -(dmean + 0.5 r dvar / sd) / sd, shape (S, D, q)
        if dvar is None:
            dz = -dmean * inv_sd[:, :, None]
        else:
            dz = -(dmean + (0.5 * r * inv_sd)[:, :, None] * dvar) * inv_sd[:, :, None]
        diag = diagonal_blocks(inv_sd)
        blocks = [diag]
        for sl in self._slices:
            blocks.append(dz[:, :, sl])
        if self._base_index is not None:
            if self._base_index < len(blocks):
                blocks[self._base_index] = blocks[self._base_index] - diag
            else:
                blocks.append(-diag)
        return r, blocks

    def sample(self, target_key, batch, rng):
        """Draw ``x_next: (S, D)`` from the GP predictive given the inputs (and base)."""
        if target_key != self.target:
            return super().sample(target_key, batch, rng)
        keys = [k for k in self.key_list if k != self.target]
        batch = self.check_batch(batch, keys)
        Z = self.gp_inputs(batch)
        mean, var = self.predictor.mean_var(Z)
        check_prediction(type(self).__name__, mean, var, (Z.shape[0], self.residual_dim))
        draw = mean + np.sqrt(var) * as_generator(rng).standard_normal(mean.shape)
        if self.base is not None:
            draw = draw + batch[self.base]
        return draw


def diagonal_blocks(d: np.ndarray) -> np.ndarray:
    """``(S, D, D)`` diagonal matrices from their diagonals ``d: (S, D)``."""
    S, D = d.shape
    if S == 1:
        return np.diag(d[0])[None]
    out = np.zeros((S, D, D))
    idx = np.arange(D)
    out[:, idx, idx] = d
    return out
