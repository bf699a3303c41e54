"""Simulated environments a policy acts in, each with its scripted experts and demonstration recording:
`tabletop` (the embedded MuJoCo benchmark: scenes, tasks, perturbations, experts, LeRobot recording, scene
VQA) and `libero` (LIBERO's env, run in a side environment of its own, its experts and recording). How a
policy is judged on them is `ervla.eval`."""
