# ecmfate: the quick look at the paper's study: config/config.yaml with one seed instead of three
# (the same grid, figures and model; a third of the simulations). Run it as
#   make figures CONFIG=config/quick.yaml
# (which is `snakemake --cores 2 --configfile config/quick.yaml`). Its results share results/ with the
# full study: seed 1 of the full study is this run, so the full study afterwards runs only seeds 2 and 3.
# Numbers must be YAML numbers: write 1.0e-3, not 1e-3 (PyYAML reads 1e-3 as a string; the schema refuses it).

# Replicate seeds: every grid point runs once per seed; one homeostasis per (tissue, seed) is
# shared by all reconstructions of that tissue and seed.
seeds: [1]

# Tissue types (paper Sec. 3): link fraction chi_l and unlinking frequency nu_d, the same before
# and after the injury.
tissues:
  regular:  {chi_l: 0.1,  nu_d: 1.0e-3}
  moderate: {chi_l: 0.35, nu_d: 1.0e-2}
  dynamic:  {chi_l: 0.35, nu_d: 1.0e-1}

# The reconstruction grid: tissue x nu_f* x P_f x nu_D*.
grid:
  tissue: [regular, moderate, dynamic]
  nu_f: [0.25, 1, 2]
  P_f: [0, 0.1, 0.2, 0.3, 0.4, 0.5]
  nu_D: [0.5, 1]

# Model-parameter overrides applied to every simulation (names of ecmfate.params.Params;
# `ecmfate info` and docs/model.md list them). Changing one reruns every simulation.
model: {}

# Region over which the quantifiers enter Upsilon in the figures: wound | domain.
region: wound

# What each figure shows (grid points must be in the grid above).
figures:
  snapshots:            # Figs. 3 and 4: rows (I) and (II), columns before the cut and after it
    fig3_regular: {tissue: regular, nu_D: 0.5, seed: 1, rows: [[0.25, 0.2], [2, 0.5]]}
    fig4_dynamic: {tissue: dynamic, nu_D: 0.5, seed: 1, rows: [[0.25, 0.2], [2, 0.5]]}
  times_after_injury: [0.2, 10, 20, 80]
  upsilon:              # Figs. 5-8: Upsilon vs P_f, one curve per nu_f*
    fig5_upsilon_regular:  {tissues: [regular], nu_D: 0.5}
    fig6_upsilon_moderate: {tissues: [moderate], nu_D: 0.5}
    fig7_upsilon_dynamic:  {tissues: [dynamic], nu_D: 0.5}
    fig8_upsilon_nuD1:     {tissues: [regular, moderate, dynamic], nu_D: 1}
  model: {tissue: regular, nu_f: 2, P_f: 0.5, nu_D: 0.5, seed: 1}   # Fig. 1 (right)
  videos:               # supplementary videos S1-S4
    S1: {tissue: regular, nu_f: 0.25, P_f: 0.2, nu_D: 0.5, seed: 1}
    S2: {tissue: regular, nu_f: 2, P_f: 0.5, nu_D: 0.5, seed: 1}
    S3: {tissue: dynamic, nu_f: 0.25, P_f: 0.2, nu_D: 0.5, seed: 1}
    S4: {tissue: dynamic, nu_f: 2, P_f: 0.5, nu_D: 0.5, seed: 1}
  video_snapshot_every: 1.0   # t_ref between video frames (the video runs repeat the grid run with more snapshots)
  video_fps: 8
