"""PyBullet worlds (cloth, humanoid) and dataset I/O. Needs nothing from the rest of gpfactors.

Installed with the ``sim`` extra (``pip install "gpfactors[sim]"``: pybullet, matplotlib);
importing ``gpfactors.sim`` without pybullet raises ``ModuleNotFoundError`` naming that
extra. The package checks that pybullet is installed without importing it: the worlds
import it when they start, so dataset I/O and plotting never load it.

Import from the submodules (``gpfactors.sim.cloth``, ``gpfactors.sim.dataset``,
``gpfactors.sim.humanoid``).

Cloth: ``dataset`` (the real data's CSV layout and .npz: ``load_cloth_dataset``,
``write_cloth_dataset``, ``ClothTrajectory``), ``cloth`` (the PyBullet world,
``ClothParams``, the stretch monitor), ``trajectories`` (butterfly corner paths),
``swing_dataset`` (``simulate_swing``, ``make_swing_dataset`` in parallel workers),
``cloth_plot`` (snapshots, corner paths, GIF/MP4 animations; matplotlib).

Humanoid: ``humanoid`` (the PyBullet world, ``JOINT_NAMES``, ``STANDING_POSE``),
``humanoid_sensors`` (gyro, 8 foot pressures, the d_t features), ``trials``
(``run_trial``, ``run_trials``, ``TrialPool``, ``TrialResult``), ``demonstrations``
(``make_demonstration``: squat, shallow-squat, one-leg, weight-shift), ``mocap``
(DeepMimic clips -> joint vectors), ``joint_trajectory`` (files for ``gpfactors replay``),
``motions`` (a demonstration, clip or file by name: the ``--motion`` of replay and imitate),
``animation`` (trials drawn by PyBullet's CPU renderer, side by side, as GIF or MP4: the
``--animate`` of replay and imitate).
"""

import importlib.util as _importlib_util

#: how to install what this package needs
INSTALL_HINT = 'pip install "gpfactors[sim]"'

if _importlib_util.find_spec("pybullet") is None:
    raise ModuleNotFoundError(f"gpfactors.sim needs PyBullet, which is not installed: {INSTALL_HINT}",
                              name="pybullet")
