# Figures: each figure is its own job whose inputs are exactly the data it needs, its script
# and its plotting module, so editing one plot reruns only that plot (showyourwork style).

wildcard_constraints:
    snapfig=_alt(SNAPSHOT_FIGS),
    upsfig=_alt(UPSILON_FIGS),
    appfig=_alt(APPENDIX_FIGS),


rule fig_model:
    """Fig. 1 (right): the model components at several times of one reconstruction."""
    input:
        run=point_path(RECONSTRUCTION, **FIGURES["model"]) if "model" in FIGURES else [],
        script="workflow/scripts/fig_model.py",
        module=plot_module("snapshots"),
    output:
        pdf="results/figures/fig1_model.pdf",
        png=report("results/figures/fig1_model.png", caption="../report/fig1_model.rst", category="Figure 1"),
    log:
        "logs/figures/fig1_model.log",
    params:
        point=FIGURES.get("model", {}),
        times=FIGURES.get("times_after_injury", [0.2, 10, 20, 80]),
    conda:
        "../../environment.yml"
    script:
        "../scripts/fig_model.py"


rule fig_snapshots:
    """Figs. 3 and 4: the tissue before the injury and rows (I)/(II) at the chosen times."""
    input:
        runs=snapshot_inputs,
        script="workflow/scripts/fig_snapshots.py",
        module=plot_module("snapshots"),
    output:
        pdf="results/figures/{snapfig}.pdf",
        png=report("results/figures/{snapfig}.png", caption="../report/fig_snapshots.rst", category="Figures 3-4"),
    log:
        "logs/figures/{snapfig}.log",
    params:
        spec=lambda wc: FIGURES["snapshots"][wc.snapfig],
        tissue=lambda wc: TISSUES[FIGURES["snapshots"][wc.snapfig]["tissue"]],
        times=FIGURES.get("times_after_injury", [0.2, 10, 20, 80]),
    conda:
        "../../environment.yml"
    script:
        "../scripts/fig_snapshots.py"


rule fig_upsilon:
    """Figs. 5-8: Upsilon vs P_f, one curve per nu_f*, mean +- s.d. over the seeds."""
    input:
        csv=upsilon_inputs,
        script="workflow/scripts/fig_upsilon.py",
        module=plot_module("upsilon"),
    output:
        pdf="results/figures/{upsfig}.pdf",
        png=report("results/figures/{upsfig}.png", caption="../report/fig_upsilon.rst", category="Figures 5-8"),
    log:
        "logs/figures/{upsfig}.log",
    params:
        spec=lambda wc: FIGURES["upsilon"][wc.upsfig],
        runs=upsilon_manifest,
        tissues=TISSUES,
        region=REGION,
    conda:
        "../../environment.yml"
    script:
        "../scripts/fig_upsilon.py"


rule fig_phase_upsilon:
    """Beyond the paper: heat maps of mean Upsilon over (nu_f*, P_f) per tissue and nu_D*."""
    input:
        table=UPSILON_TABLE,
        script="workflow/scripts/fig_phase_upsilon.py",
        module=plot_module("upsilon"),
        outcomes=package_file("outcomes.py"),
    output:
        pdf="results/figures/phase_upsilon.pdf",
        png=report("results/figures/phase_upsilon.png", caption="../report/phase_upsilon.rst",
                   category="Beyond the paper"),
    log:
        "logs/figures/phase_upsilon.log",
    params:
        region=REGION,
    conda:
        "../../environment.yml"
    script:
        "../scripts/fig_phase_upsilon.py"


rule fig_appendix:
    """Appendix figures drawn from the model definitions (no simulation data)."""
    input:
        script="workflow/scripts/fig_appendix.py",
        module=plot_module("appendix"),
    output:
        pdf="results/figures/{appfig}.pdf",
        png=report("results/figures/{appfig}.png", caption="../report/fig_appendix.rst", category="Appendix"),
    log:
        "logs/figures/{appfig}.log",
    params:
        model=config.get("model", {}),
    conda:
        "../../environment.yml"
    script:
        "../scripts/fig_appendix.py"


rule table1:
    """Table 1 generated from the parameter dataclass actually used."""
    input:
        script="workflow/scripts/table1.py",
    output:
        csv=report("results/tables/table1_parameters.csv", caption="../report/table1.rst", category="Tables"),
        md="results/tables/table1_parameters.md",
    log:
        "logs/tables/table1.log",
    params:
        model=config.get("model", {}),
        tissues=TISSUES,
        grid=GRID,
    conda:
        "../../environment.yml"
    script:
        "../scripts/table1.py"


rule video:
    """Supplementary videos S1-S4: tissue before the injury, the reconstruction, Upsilon(t)."""
    input:
        run=lambda wc: RECONSTRUCTION.format(**video_point(wc.video)),
        csv=lambda wc: QUANTIFIERS.format(**video_point(wc.video)),
        script="workflow/scripts/video.py",
        module=plot_module("video"),
    output:
        report("results/videos/{video}.mp4", caption="../report/video.rst", category="Videos"),
    log:
        "logs/videos/{video}.log",
    params:
        point=lambda wc: FIGURES["videos"][wc.video],
        fps=FIGURES.get("video_fps", 8),
        region=REGION,
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    conda:
        "../../environment.yml"
    script:
        "../scripts/video.py"


# ------------------------------------------------------- run diagnostics
# (DIAGNOSTIC_FIGS and diagnostic_targets are in common_study.smk)
wildcard_constraints:
    diagfig=_alt(sorted(DIAGNOSTIC_FIGS)),


rule fig_diagnostics:
    """Run diagnostics of one reconstruction of Figs. 3-4: wound and intact bands over time (cells,
    fibres, links, signals, link fraction, the gating factors of nu_a(X)) and maps of nu_a(X) at the
    end of the homeostasis (`ecmfate diagnose` draws the same figure for any run)."""
    input:
        run=lambda wc: point_path(RECONSTRUCTION, **DIAGNOSTIC_FIGS[wc.diagfig]),
        script="workflow/scripts/fig_diagnostics.py",
        module=plot_module("diagnostics"),
    output:
        pdf="results/figures/diagnostics/{diagfig}.pdf",
        png=report("results/figures/diagnostics/{diagfig}.png", caption="../report/fig_diagnostics.rst",
                   category="Run diagnostics"),
    log:
        "logs/figures/diagnostics/{diagfig}.log",
    params:
        title=lambda wc: (f"{wc.diagfig}: " + ", ".join(f"{k} {v}" for k, v in DIAGNOSTIC_FIGS[wc.diagfig].items())),
    conda:
        "../../environment.yml"
    script:
        "../scripts/fig_diagnostics.py"
