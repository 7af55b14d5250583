"""PyBullet worlds (cloth, humanoid) and dataset I/O. Needs nothing from the rest of gpfactors.

Import from the submodules (``gpfactors.sim.cloth``, ``gpfactors.sim.dataset``,
``gpfactors.sim.humanoid``); pybullet is only loaded by the worlds that need it.

Cloth: ``dataset`` (the real data's CSV layout and .npz: ``load_cloth_dataset``,
``write_cloth_dataset``, ``ClothTrajectory``), ``cloth`` (the PyBullet world,
``ClothParams``, the stretch monitor), ``trajectories`` (butterfly corner paths),
``swing_dataset`` (``simulate_swing``, ``make_swing_dataset`` in parallel workers),
``cloth_plot`` (snapshots, corner paths, GIF/MP4 animations).

Humanoid: ``humanoid`` (the PyBullet world, ``JOINT_NAMES``, ``STANDING_POSE``),
``humanoid_sensors`` (gyro, 8 foot pressures, the d_t features), ``trials``
(``run_trial``, ``run_trials``, ``TrialPool``, ``TrialResult``), ``demonstrations``
(``make_demonstration``: squat, shallow-squat, one-leg, weight-shift), ``mocap``
(DeepMimic clips -> joint vectors), ``joint_trajectory`` (files for ``gpfactors replay``).
"""
