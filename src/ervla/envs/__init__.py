"""Simulated environments a policy acts in, each with its scripted experts and demonstration recording:
`tabletop` (the embedded MuJoCo benchmark: scenes, tasks, perturbations, experts, LeRobot recording, scene
VQA) and LIBERO (`ervla.eval.libero` for now: its env runs in a side environment of its own)."""
