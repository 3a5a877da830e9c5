"""IMCopilot training: the in-hand envs, PPO teacher, distilled student, router, and evaluation.

None of it is served; the serving package (``services.copilot_server``) loads only what these export.

    train.py          ``dexmode train copilot``: teacher -> student -> ``<out>/<skill>/``
    router.py         ``dexmode train copilot-experts``: per-object runs behind one router
    evaluate.py       ``dexmode eval copilot``: the Table-I analog (student, teacher, gait baseline)
    envs.py           rsl_rl ``VecEnv`` over several ``sim.envs.inhand.InHandVecEnv`` instances
    teacher.py        PPO teacher (rsl_rl ``PPO``, our linear loop)
    student.py        latent distillation of the teacher
    gait_baseline.py  the open-loop finger gait
    metrics.py        per-iteration CSV and TensorBoard metrics
"""
