"""Rule video: supplementary videos S1-S4 (tissue before the injury, the reconstruction with
the wound dashed, Upsilon(t)). Thin wrapper of :func:`ecmfate.plotting.video.render_video`."""


from ecmfate.io import read_run
from ecmfate.plotting.snapshots import pre_injury
from ecmfate.plotting.style import run_logged
from ecmfate.plotting.video import render_video
from ecmfate.tables import read_quantifiers, upsilon_series

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    run = read_run(smk.input.run)
    pre = pre_injury(run.snapshots)
    frames = [s for s in run.snapshots if s.phase in ("injured", "reconstruction")]
    series = upsilon_series(read_quantifiers(smk.input.csv), smk.params.region)
    point = dict(smk.params.point)
    title = f"(video {smk.wildcards.video}, {point.get('tissue', '')}, seed {point.get('seed', '')})"
    render_video(pre, frames, series, run.params, smk.output[0], fps=int(smk.params.fps), title=title)
    print(f"video {smk.wildcards.video}: {len(frames)} frames at {smk.params.fps} fps -> {smk.output[0]}")


run_logged(main, smk.log[0])
