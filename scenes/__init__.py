"""MuJoCo-only: the task worlds, their physics, the controller, scripted experts.

This package never imports torch; what it exchanges with `policy` is numpy arrays.
"""
