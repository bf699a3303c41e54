"""LIBERO as an environment: suites and their step caps (suites), the in-process env adapter (env), env
worker processes in LIBERO's own venv (worker), privileged scene geometry (scene), the scripted experts
(expert: pick-and-place and goal sequencing, on the Panda's servo step in panda; articulated: drawers and
knobs; push; insert: into a cavity through a side opening) and demonstrations written as calibrated LeRobot
datasets (record). The evaluation of a policy on it is `ervla.eval.libero`.

The simulator itself needs the `libero` extra (mujoco<4), which lives in its own environment
(`scripts/setup_libero.sh` -> .libero/venv); these modules import it only inside env worker processes.
"""
