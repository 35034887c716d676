"""Torch-only: networks, diffusion, Diff-Control, baselines, encoders, datasets, training.

This package never imports MuJoCo or viser; what it exchanges with `scenes` is numpy arrays.
"""
