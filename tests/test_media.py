"""What a user watches and tracks: eval.py's --video with its overlay, the training scripts' --capture-video, and
--track (Weights & Biases, offline here), on the real HalfCheetah-v5 with headless EGL rendering."""
import glob
import os
import subprocess
import sys

import pytest

from conftest import run_in_process, script

TINY = ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2", "--update-epochs", "2"]


@pytest.fixture
def tiny_checkpoint(tiny_checkpoints):
    return tiny_checkpoints["trident_ppo_lstm"]


def test_video_renders_each_step_with_the_attack_and_the_detector_marked(tiny_checkpoint, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "episode.gif"
    command = [sys.executable, script("eval.py"), tiny_checkpoint, "--attack", "fgsm", "--p-attack", "1", "--episodes",
               "1", "--max-steps", "5", "--calibration-episodes", "0", "--workers", "1", "--no-progress", "--video",
               str(out)]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "wrote" in result.stdout
    frames = imageio.mimread(out)
    assert len(frames) == 5 and frames[0].shape[:2] == (320, 480)
    for frame in frames:  # the bar across the top, and the orange mark of an attacked step (p_attack 1)
        assert frame[10, 330, :3].max() < 40
        red, green, blue = (int(c) for c in frame[11, 402, :3])
        assert red > 200 and 100 < green < 220 and blue < 90, (red, green, blue)
    assert frames[1][100:300].std() > 20  # below the bar: the rendered scene


@pytest.mark.parametrize("backend", ["nonsense", "glfw"])  # not a backend; a windowed one with no display
def test_video_without_a_working_gl_backend_names_mujoco_gl_egl_in_one_line(tiny_checkpoint, tmp_path, backend):
    command = [sys.executable, script("eval.py"), tiny_checkpoint, "--episodes", "1", "--no-progress", "--video",
               str(tmp_path / "v.mp4")]
    env = {key: value for key, value in os.environ.items() if key != "DISPLAY"}
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**env, "MUJOCO_GL": backend})
    assert result.returncode == 2 and "MUJOCO_GL=egl" in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "v.mp4").exists()


@pytest.mark.parametrize("name, video", [("trident_ppo_lstm", True), ("sb3_baseline", False)])
def test_track_logs_to_weights_and_biases_and_capture_video_records_env_0(name, video, tmp_path):
    """--track is CleanRL's: a W&B run (offline: no server, no account) that mirrors the tensorboard events, which
    are written with or without it; --capture-video records env 0's episodes into the run folder, as CleanRL's does
    (SB3's: the same gymnasium RecordVideo, left out here: its smallest run renders 512 frames, ~30 s)."""
    import imageio.v2 as imageio

    flags = [*TINY, "--total-timesteps", "128", "--threads", "1"] if name != "sb3_baseline" else \
        ["--total-timesteps", "512", "--no-progress"]  # the smallest runs: one rollout
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true", "MUJOCO_GL": "egl"}
    result = subprocess.run([sys.executable, script(f"{name}.py"), *flags, "--track", "--wandb-project-name", "t",
                             *(["--capture-video"] if video else [])], cwd=tmp_path, env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    assert glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))
    (offline,) = glob.glob(os.path.join(run_dir, "wandb", "offline-run-*"))
    assert glob.glob(os.path.join(offline, "*.wandb"))
    if video:
        videos = sorted(glob.glob(os.path.join(run_dir, "videos", "*.mp4")))
        assert videos and len(imageio.mimread(videos[0], memtest=False)) >= 60  # env 0's steps of its first episode


def test_without_track_there_is_no_wandb_run_but_tensorboard_events_all_the_same(tmp_path):
    result = run_in_process([sys.executable, script("trident_ppo_lstm.py"), *TINY, "--total-timesteps", "128",
                             "--no-save-model", "--threads", "1"], tmp_path)
    assert result.returncode == 0, result.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    assert glob.glob(os.path.join(run_dir, "events.out.tfevents.*")) and not os.path.exists(os.path.join(run_dir,
                                                                                                            "wandb"))


def test_capture_video_without_a_working_gl_backend_names_mujoco_gl_egl_in_one_line(tmp_path):
    env = {key: value for key, value in os.environ.items() if key != "DISPLAY"}
    result = subprocess.run([sys.executable, script("trident_ppo_lstm.py"), *TINY, "--total-timesteps", "256",
                             "--capture-video"], cwd=tmp_path, env={**env, "MUJOCO_GL": "glfw"}, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 2 and "MUJOCO_GL=egl" in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "runs").exists()
