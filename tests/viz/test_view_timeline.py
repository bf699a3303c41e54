"""`ervla view`: the slider runs over every step of an episode, and rotation curves do not wrap."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from ervla.cli import main

T, EMBEDDED = 30, 10  # an episode longer than the frames the page embeds (206 steps vs 200 in the demo)


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.data.synthetic import make_episode

    root = tmp_path_factory.mktemp("timeline") / "ds"
    write_lerobot_dataset([make_episode(seed=0, length=T, image_size=(32, 48), episode_id="0")], root)
    out = root.parent / "view.html"
    assert main(["view", str(root), "--out", str(out), "--max-frames", str(EMBEDDED)]) == 0
    return out.read_text()


def test_the_slider_has_one_position_per_step(page):
    (slider,) = re.findall(r'<input class="t" type="range"[^>]*>', page)
    assert re.search(r'min="0"', slider) and re.search(rf'max="{T - 1}"', slider)  # T positions


# a DOM just large enough for the page's script: one episode, its slider, label, image, cursor, CoT table
HARNESS = """
const handlers = {};
const el = (props) => Object.assign({ dataset: {}, setAttribute(k, v) { this[k] = v; },
  addEventListener(type, fn) { handlers[props.name + ':' + type] = fn; } }, props);
const slider = el({ name: 'slider', value: 0 }), label = el({ name: 'label', textContent: '' });
const img = el({ name: 'img', src: '' }), cot = el({ name: 'cot', innerHTML: '' });
const cursor = el({ name: 'cursor', dataset: { x0: '0', w: '100' } });
const ep = el({ name: 'ep',
  querySelector: (s) => ({ 'script.data': { textContent: DATA }, 'input.t': slider, '.tlabel': label,
    'tbody.cot': cot, 'button.play': el({ name: 'play' }) })[s],
  querySelectorAll: (s) => ({ 'img.view': [img], 'line.cursor': [cursor] })[s] });
const document = { querySelectorAll: () => [ep] };
SCRIPT
const seen = [];
for (const t of [0, 1, TLAST]) {
  slider.value = t; handlers['slider:input']();
  seen.push({ label: label.textContent, src: img.src, x: +cursor.x1 });
}
handlers['ep:keydown']({ key: 'ArrowRight' });  // at the last step: stays there
seen.push({ label: label.textContent, src: img.src, x: +cursor.x1 });
console.log(JSON.stringify(seen));
"""


@pytest.mark.skipif(shutil.which("node") is None, reason="needs node to run the page's script")
def test_the_label_counts_steps_and_names_the_frame_it_shows(page):
    data = re.search(r'<script class="data" type="application/json">(.*?)</script>', page, re.S).group(1)
    script = re.findall(r"<script>(.*?)</script>", page, re.S)[-1]
    program = HARNESS.replace("SCRIPT", script).replace("TLAST", str(T - 1)).replace("DATA", json.dumps(data))
    first, second, last, after = json.loads(
        subprocess.run(["node"], input=program, capture_output=True, text=True, check=True).stdout
    )
    ts = json.loads(data)["t"]
    assert len(ts) == EMBEDDED and ts[-1] == T - 1
    assert first["label"].startswith(f"step 1/{T}  t=0")
    assert (
        second["label"].startswith(f"step 2/{T}  t=1")
        and f"showing t=0 ({EMBEDDED} of {T}" in second["label"]
    )
    assert second["src"] == first["src"]  # the latest embedded frame at or before the step
    assert last["label"].startswith(f"step {T}/{T}") and "showing" not in last["label"]
    assert last["x"] == 100 and after == last


def test_rotation_curves_do_not_wrap_at_pi():
    """A top-down gripper turning through angle pi: the stored axis-angle state flips sign, the chart's
    does not."""
    from types import SimpleNamespace

    from ervla.geometry import matrix_to_rotation, rotation_to_matrix
    from ervla.viz.view import plotted_state

    angles = np.linspace(np.pi - 0.3, np.pi + 0.3, 25)
    rot = rotation_to_matrix(angles[:, None] * np.array([1.0, 0.0, 0.0]), "axis_angle")
    stored = np.concatenate([np.zeros((25, 3)), matrix_to_rotation(rot, "axis_angle"), np.ones((25, 1))], 1)
    ep = SimpleNamespace(arms={"main": None}, state_vector=lambda: stored.astype(np.float32))
    assert np.abs(np.diff(stored[:, 3:6], axis=0)).max() > np.pi
    assert np.abs(np.diff(plotted_state(ep), axis=0)).max() < 0.1


def test_absolute_euler_action_curves_do_not_wrap_but_deltas_are_kept():
    from types import SimpleNamespace

    from ervla.data.episode import ActionField, ActionSpec
    from ervla.geometry import wrap_angle
    from ervla.viz.view import plotted_actions

    yaw = wrap_angle(np.linspace(np.pi - 0.3, np.pi + 0.3, 25))  # jumps from +pi to -pi midway
    actions = np.stack([np.zeros(25), np.zeros(25), yaw], 1)
    fields = (ActionField("main", "rot", 3),)
    absolute = SimpleNamespace(actions=actions, action_spec=ActionSpec("absolute_ee", "base", fields))
    assert np.abs(np.diff(plotted_actions(absolute), axis=0)).max() < 0.1
    delta = SimpleNamespace(actions=actions, action_spec=ActionSpec("delta_ee", "base", fields))
    np.testing.assert_array_equal(plotted_actions(delta), actions)
