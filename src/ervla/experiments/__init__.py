"""Workflows that compose the layers below: the ablation and backbone studies and the demo share
`stages` (a simulator corpus, a cached closed-loop evaluation, the summary of episode records)."""
