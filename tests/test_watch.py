"""Watching walkers (docs/cli.md): ``python -m experiments.render`` and the runner's
``--render-every`` write clips of the best walker of each population, on the real physics, each
episode at least ``clips.MIN_FRAMES`` frames (a short or ended episode holds its last frame).

One tiny stand-in-evaluation POET run (30-step horizon); the rollouts compile ``env.step`` once
(~20-40 s on 2 CPU cores unless the compilation cache holds it), shared by every test here."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from experiments import render as render_cli
from experiments import runner
from poetjax import clips

HORIZON = 30


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("watch") / "poet"
    runner.main("poet", ["--preset", "smoke", "--fake-eval", "--set", f"max_steps={HORIZON}",
                         "--generations", "4", "--render-every", "4", "--out", str(d)])
    return d


def _frames(path):
    im = Image.open(path)
    return im.n_frames, im


def test_render_every_writes_one_clip_per_interval(run):
    assert sorted(p.name for p in (run / "clips").iterdir()) == ["gen00004.gif"]
    n, im = _frames(run / "clips" / "gen00004.gif")
    pairs = json.loads((run / "metrics.jsonl").read_text().splitlines()[3])["active_pairs"]
    assert n == clips.MIN_FRAMES * pairs  # one held-to-40-frames episode per active pair
    assert im.size == (480, 240)


def test_render_program_writes_the_best_walker(run, tmp_path, capsys):
    out = tmp_path / "best.gif"
    res = render_cli.main([str(run), "--out", str(out)])
    n, im = _frames(out)
    assert n >= clips.MIN_FRAMES and n == res["frames"]
    final = np.load(run / "final_population.npz")
    pairs = final["weights"].shape[0]
    assert len(res["segments"]) == pairs
    for i, seg in enumerate(res["segments"]):  # the fittest individual of each pair
        assert seg["index"] == int(np.argmax(final["fitness"][i]))
    # the episode (30 steps, 16 states drawn) is held on its last state up to 40 frames: the
    # frames after the 16th show the same walker (only the frame counter in a corner changes)
    def frame(i):
        im.seek(i)
        return np.asarray(im.convert("RGB"), np.int16)

    def changed(a, b):  # fraction of pixels that differ clearly (GIF palettes differ slightly)
        return (np.abs(a - b).sum(-1) > 60).mean()

    held, moving = changed(frame(15), frame(39)), changed(frame(0), frame(15))
    assert held < 0.003 and moving > 10 * held, (held, moving)
    assert "frames ->" in capsys.readouterr().out


def test_render_one_pair_k_best_and_refusals(run, tmp_path):
    out = tmp_path / "pair0.mp4"  # no ffmpeg in the test environment: a GIF, with a note
    res = render_cli.main([str(run), "--pair", "0", "--best", "2", "--every", "3", "--out",
                           str(out)])
    assert [s["label"] for s in res["segments"]] == ["pair 0 (env 0)"] * 2
    fit = np.load(run / "final_population.npz")["fitness"][0]
    assert [s["index"] for s in res["segments"]] == list(np.argsort(-fit, kind="stable")[:2])
    if not clips.mp4_available():
        assert res["path"].endswith(".gif") and "GIF instead" in res["note"]
    assert res["frames"] == 2 * clips.MIN_FRAMES  # 11 states every 3rd, held to 40 each
    with pytest.raises(SystemExit, match=r"--pair = 9 is invalid: must be an int in \[0, "):
        render_cli.main([str(run), "--pair", "9", "--out", str(tmp_path / "x.gif")])
    with pytest.raises(SystemExit, match=r"--out = .* is invalid: must end in .gif or .mp4"):
        render_cli.main([str(run), "--out", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit, match=r"--steps = 31 is invalid: must be an int in \[1, 30\]"):
        render_cli.main([str(run), "--steps", "31", "--out", str(tmp_path / "x.gif")])
    with pytest.raises(SystemExit, match=r"no config.json \(not a run directory\)"):
        render_cli.main([str(tmp_path), "--out", str(tmp_path / "x.gif")])
    assert not (tmp_path / "x.gif").exists()


def test_frame_indices_hold_the_last_state():
    assert clips.frame_indices(5, 2, 6) == [0, 2, 4, 4, 4, 4]
    assert clips.frame_indices(101, 2) == list(range(0, 101, 2))  # 51 >= 40: nothing held
    assert clips.default_every(100) == 2 and clips.default_every(1000) == 5
