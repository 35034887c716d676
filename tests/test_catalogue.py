"""The catalogue, the presets and the typed method options.

- The preset table says what trained each shipped checkpoint: its options and image-encoder
  width are the ones in the checkpoint's config.json.
- A config's options are the method's own dataclass and survive JSON both ways.
- Every list of methods and tasks comes from one place.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from app.catalogue import METHODS, TASKS, method, task
from app.checkpoints import available_methods, checkpoint_dir
from app.presets import PRESETS, preset
from policy.config import METHODS as POLICY_METHODS
from policy.config import PolicyConfig
from policy.diffusion_policy import DiffusionOptions
from policy.errors import ConfigError
from policy.registry import SPECS

SHIPPED = [(t, m) for t in ("cosine", "duck", "drum") for m, why in available_methods(t).items()
           if why is None and (t, m) in PRESETS]  # fmt: skip


@pytest.mark.parametrize("task_name, method_name", SHIPPED)
def test_the_preset_row_is_what_trained_the_shipped_checkpoint(task_name, method_name):
    data = json.loads((checkpoint_dir(task_name, method_name) / "config.json").read_text())
    shipped = PolicyConfig.from_dict(data["config"])
    row = preset(task_name, method_name)
    if isinstance(row.options, DiffusionOptions):
        # Diff-Control's stage-two options (blind training) are its own; compare the shared.
        shared = [f.name for f in dataclasses.fields(DiffusionOptions)]
        assert {k: getattr(shipped.method_options, k) for k in shared} == {
            k: getattr(row.options, k) for k in shared
        }
    else:
        assert shipped.method_options == row.options
    if shipped.image_size is not None:
        assert shipped.vision_width == row.vision_width


def test_options_are_the_methods_dataclass_and_survive_json():
    config = PolicyConfig(
        method="diff_control",
        task="duck",
        action_dim=7,
        state_dim=7,
        image_size=32,
        lang_dim=384,
        method_options={"unet": {"down_dims": [16, 32]}, "inference_steps": 4},
    )
    options = config.method_options
    assert type(options) is SPECS["diff_control"].options_class
    assert options.unet.down_dims == (16, 32) and options.inference_steps == 4
    again = PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config and type(again.method_options) is type(options)
    # the base of a Diff-Control: the options Diffusion Policy also has, nothing else
    base = config.for_method("diffusion_policy")
    assert type(base.method_options) is DiffusionOptions
    assert base.method_options.unet == options.unet
    with pytest.raises(ConfigError, match="inference_steps"):
        PolicyConfig(method="diffusion_policy", task="cosine", action_dim=1, state_dim=1,
                     method_options={"inference_steps": 0})  # fmt: skip


def test_one_list_of_methods_and_tasks():
    assert set(METHODS) == set(POLICY_METHODS) == set(SPECS)
    for name in METHODS:
        info = method(name)
        assert info.label and len(info.colour) == 3 and info.hex_colour.startswith("#")
    assert len({m.colour for m in METHODS.values()}) == len(METHODS)  # told apart in figures
    for (task_name, method_name), row in PRESETS.items():
        assert task_name in TASKS and method_name in METHODS
        assert type(row.options) is SPECS[method_name].options_class
        if SPECS[method_name].needs_image:
            assert task(task_name).simulated
    # Table II's five carry the paper's numbers for both of its tasks
    paper = [m for m in METHODS.values() if m.paper]
    assert len(paper) == 5 and all({"duck", "drum"} <= set(m.paper) for m in paper)


def test_cli_choices_come_from_the_catalogue():
    from app.cli import build_parser

    parser = build_parser()
    for command in ("eval", "train"):
        sub = parser._subparsers._group_actions[0].choices[command]
        choices = {a.dest: a.choices for a in sub._actions if a.choices}
        assert list(choices["method"]) == list(METHODS), command
        assert list(choices["task"]) == list(TASKS), command
