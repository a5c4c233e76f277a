# Smoke workflow: a tiny domain, short times and a small grid that still runs every rule and
# draws every figure. Used by the test suite: `snakemake --cores 2 --configfile config/smoke.yaml`.
seeds: [1]
tissues:
  regular:  {chi_l: 0.1,  nu_d: 1.0e-3}
  moderate: {chi_l: 0.35, nu_d: 1.0e-2}
  dynamic:  {chi_l: 0.35, nu_d: 1.0e-1}
grid:
  tissue: [regular, moderate, dynamic]
  nu_f: [0.25, 2]
  P_f: [0.2, 0.5]
  nu_D: [0.5, 1]
model:
  domain_area: 144.0       # side 12 (the paper: 1300)
  n_fibers: 177            # the paper's density 1600/1300
  N_omega: 144             # 12 x 12 PIC boxes of the paper's size
  n_cells_target: 21       # the paper's density 190/1300
  t_homeostasis: 4.0
  t_reconstruction: 2.0
  snapshot_times: [0.2, 0.5, 1.0, 2.0]
  snapshot_every: 1.0
region: wound
figures:
  snapshots:
    fig3_regular: {tissue: regular, nu_D: 0.5, seed: 1, rows: [[0.25, 0.2], [2, 0.5]]}
    fig4_dynamic: {tissue: dynamic, nu_D: 0.5, seed: 1, rows: [[0.25, 0.2], [2, 0.5]]}
  times_after_injury: [0.2, 0.5, 1.0, 2.0]
  upsilon:
    fig5_upsilon_regular:  {tissues: [regular], nu_D: 0.5}
    fig6_upsilon_moderate: {tissues: [moderate], nu_D: 0.5}
    fig7_upsilon_dynamic:  {tissues: [dynamic], nu_D: 0.5}
    fig8_upsilon_nuD1:     {tissues: [regular, moderate, dynamic], nu_D: 1}
  model: {tissue: regular, nu_f: 2, P_f: 0.5, nu_D: 0.5, seed: 1}
  videos:
    S1: {tissue: regular, nu_f: 0.25, P_f: 0.2, nu_D: 0.5, seed: 1}
    S2: {tissue: regular, nu_f: 2, P_f: 0.5, nu_D: 0.5, seed: 1}
    S3: {tissue: dynamic, nu_f: 0.25, P_f: 0.2, nu_D: 0.5, seed: 1}
    S4: {tissue: dynamic, nu_f: 2, P_f: 0.5, nu_D: 0.5, seed: 1}
  video_snapshot_every: 0.25
  video_fps: 4
