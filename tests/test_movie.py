"""Movies of a scene's snapshots (`jaxvesicle.movie`): a GIF with one frame per snapshot, one colour
scale; an MP4 is refused without ffmpeg, naming the fix."""
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import movie


def _frames():
    m = jv.icosphere(2)
    x = np.asarray(m.vertices)
    xs = [x, x * np.array([1.0, 1.0, 1.2]), x * np.array([1.1, 1.0, 0.9])]   # three different shapes
    centers = [[[np.nan] * 3], [[0, 0, 1.5]], [[0, 0, 1.2]]]                 # the particle enters in frame 1
    return {"x": np.stack(xs), "faces": np.stack([m.faces] * 3), "centers": np.asarray(centers, float),
            "time": np.array([0.0, 1.0, 2.0]), "stage": np.array([1, 1, 2]), "radii": np.array([0.3]),
            "name": "test"}


def test_gif_has_a_frame_per_snapshot(tmp_path):
    from PIL import Image

    assert movie.write_movie(_frames(), tmp_path / "m.gif", fps=5, dpi=40) == 3
    im = Image.open(tmp_path / "m.gif")
    assert im.format == "GIF" and im.n_frames == 3 and im.info["duration"] == 200   # ms at 5 frames/s
    assert im.size == (int(5.6 * 40), int(4.6 * 40))
    assert not list(tmp_path.glob("*.partial*"))


def test_movie_formats_are_checked_before_rendering(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=r"a movie is \.gif or \.mp4, got 'avi'"):
        movie.write_movie(_frames(), tmp_path / "m.avi")
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(ValueError, match=r"an MP4 needs the ffmpeg program.*or write a GIF \(--movie gif\)"):
        movie.check_movie_path(tmp_path / "m.mp4")
    assert not (tmp_path / "m.mp4").exists()


def test_the_docs_movie_scene_parses():
    """docs/scene-files.md's movie comes from docs/scenes/biconcave-sequential-movie.toml: a frame
    every 10 time units over 400 (with the stage ends: 42 frames, one GIF frame each)."""
    import pathlib

    from jaxvesicle import scenes

    path = pathlib.Path(__file__).resolve().parents[1] / "docs" / "scenes" / "biconcave-sequential-movie.toml"
    sc = scenes.load_scene(str(path))
    assert sc.vesicle["level"] == 3 and sc.output["snapshot_every"] == 10.0
    assert sum(st.max_steps for st in sc.stages) == 40_000
