"""`flope render` refuses out-of-range arguments with one line naming the option (exit 2)
before it reads the scene or writes anything; the check lives in RenderConfig.validate."""

import pytest
from typer.testing import CliRunner

from flope.cli import app
from flope.dataset import RenderConfig
from flope.dataset.render_job import RenderConfigError
from flope.errors import FlopeError
from flope.views import ViewSamplerConfig


@pytest.mark.parametrize("args, option", [
    (["--views", "0"], "--views"),
    (["--views", "-3"], "--views"),
    (["--width", "0"], "--width"),
    (["--height", "-90"], "--height"),
    (["--width", "100000"], "--width"),
    (["--min-dist", "0.6", "--max-dist", "0.5"], "--min-dist"),
    (["--min-dist", "0"], "--min-dist"),
    (["--max-dist", "nan"], "--max-dist"),
    (["--max-dist", "inf"], "--max-dist"),
    (["--workers", "-4"], "--workers"),
    (["--workers", "0"], "--workers"),
    (["--seed", "-1"], "--seed"),
])
def test_render_refuses_bad_option_in_one_line(tmp_path, args, option):
    out = tmp_path / "ds"
    # the scene does not even exist: the arguments are checked first
    r = CliRunner().invoke(app, ["render", str(tmp_path / "no-scene"), str(out), *args])
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1, r.output
    assert lines[0].startswith(f"error: {option}:"), r.output
    assert "Traceback" not in r.output
    assert not out.exists()


def test_render_config_validate_names_the_field():
    RenderConfig().validate()  # the defaults are valid
    for cfg, field in [(RenderConfig(views=0), "views"), (RenderConfig(width=True), "width"),
                       (RenderConfig(height=2.5), "height"), (RenderConfig(seed=-7), "seed"),
                       (RenderConfig(sampler=ViewSamplerConfig(min_dist_m=0.3, max_dist_m=0.2)), "sampler.min_dist_m"),
                       (RenderConfig(sampler=ViewSamplerConfig(front_prob=1.5)), "sampler.front_prob")]:
        with pytest.raises(RenderConfigError) as ei:
            cfg.validate()
        assert ei.value.field == field and f"RenderConfig.{field}:" in str(ei.value)
        assert isinstance(ei.value, FlopeError)


def test_render_dataset_validates_before_touching_out(tmp_path):
    from flope.dataset import render_dataset

    with pytest.raises(RenderConfigError, match="views"):
        render_dataset(tmp_path / "no-scene", tmp_path / "ds", RenderConfig(views=0))
    assert not (tmp_path / "ds").exists()


def test_help_names_the_ray_extra():
    """Option help is rich markup: an extra's name in brackets must reach the screen."""
    r = CliRunner().invoke(app, ["render", "--help"], env={"COLUMNS": "240"})
    assert r.exit_code == 0 and "flope[ray]" in r.output
