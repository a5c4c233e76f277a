# ecmfate: the calibration study of issue 14 -- named model variants over the paper's anchor cases.
#
#   snakemake calibration --cores 2                                   # this file is read by default
#   snakemake calibration --cores 2 --configfile config/calibration.yaml my-variants.yaml
#
# Outputs: results/calibration/<variant>/... (runs), results/calibration/runs.csv (one row per run and
# region), results/calibration/summary.csv (one row per variant and case) and
# results/calibration/summary.{pdf,png}. Nothing here touches the main grid's results.
# Each variant is a set of ecmfate.params.Params overrides (passed as `--set NAME=VALUE`); its runs
# live under its own name, so adding a variant plans only its own runs and renaming one reruns it.
# The main config's `tissues` (chi_l, nu_d) and `model:` overrides apply; `base:` below comes next,
# then the variant's `set:`. Numbers must be YAML numbers (1.0e-3, not 1e-3).
#
# Run time, measured (2026-12-15, paper size, 2 cores, `snakemake calibration --cores 2`): the whole
# plan below (24 variants; 106 homeostases, 106 injuries, 211 reconstructions) ran in five rounds as the
# study went: the first screen (15 variants x 1 seed; 8.7 min on one core, then 9.0 min on two), the
# second round (6 variants) 5.7 min, the confirmation (4 variants x seeds 2, 3) 8.8 min, the third round
# (4 rho_0 variants) 4.6 min, the lbfgs variant (3 seeds) about 15 min: about 48 min on 2 cores in all.
# Jobs: 4250 core-s (logs/benchmarks/calibration/); one variant x one seed costs 60-100 core-s with the
# cap, ~250 core-s without it (no_cap: ~700 cells, 3.4x slower reconstructions) and ~330 core-s with
# lbfgs (the dynamic tissue's runs are 5-10x slower with it). Results and the choice they led to:
# docs/model.md §6.5. Those runs used model version 2, whose default minimiser was the projected
# gradient (now the `projected_gradient` variant); with model version 3's default (lbfgs) every variant
# costs about as much as the old lbfgs variant, ~4x the times above (an estimate, not re-measured).

calibration:
  seeds: [1, 2, 3]
  screen: true          # true: every variant runs seeds[0] only, except the `confirm` variants
  confirm: [baseline, no_cap, smooth_4, smooth_8, smooth_4_N19, projected_gradient]   # the screen's best (docs/model.md §6.5), and the old minimiser
  region: wound         # region of the quantifiers in the summary (wound | domain)
  base: {}              # overrides shared by every variant

  # The anchor cases: the four runs of Figs. 3-4, regular at P_f = 0 and moderate (0.25, 0.1).
  cases:
    fig3_I:      {tissue: regular,  nu_f: 0.25, P_f: 0.2, nu_D: 0.5, figure: "Fig. 3 (I): regeneration"}
    fig3_II:     {tissue: regular,  nu_f: 2,    P_f: 0.5, nu_D: 0.5, figure: "Fig. 3 (II): scar"}
    fig4_I:      {tissue: dynamic,  nu_f: 0.25, P_f: 0.2, nu_D: 0.5, figure: "Fig. 4 (I): regeneration"}
    fig4_II:     {tissue: dynamic,  nu_f: 2,    P_f: 0.5, nu_D: 0.5, figure: "Fig. 4 (II): no scar"}
    regular_Pf0: {tissue: regular,  nu_f: 0.25, P_f: 0,   nu_D: 0.5, figure: "Fig. 5: unstructured at P_f = 0"}
    moderate_I:  {tissue: moderate, nu_f: 0.25, P_f: 0.1, nu_D: 0.5, figure: "Fig. 6: the only regeneration"}

  variants:
    # --- today's defaults
    baseline: {set: {}, note: "today's defaults: global cell cap in both phases"}
    # --- how the cell population is regulated
    no_cap:   {set: {cell_population_cap: never}, note: "nu_a(X) alone (the paper's rule); ~650 cells"}
    smooth_2: {set: {cell_population_cap: never, density_smoothing_length: 2.0},
               note: "nu_a(X) alone on densities smoothed over 2 (about 1.5 lobule radii, 2.1 PIC boxes)"}
    smooth_4: {set: {cell_population_cap: never, density_smoothing_length: 4.0},
               note: "nu_a(X) alone on densities smoothed over 4 (4.2 PIC boxes)"}
    # N_a against the smoothing length and the grid size (one regular case: the homeostasis is the point)
    smooth_1: {set: {cell_population_cap: never, density_smoothing_length: 1.0}, cases: [fig3_I],
               note: "N_a scan: smoothing over about one PIC box"}
    smooth_4_N19: {set: {cell_population_cap: never, density_smoothing_length: 4.0, N_omega: 361},
                   note: "smoothing 4 on a 19 x 19 PIC grid (N_Omega = 361: not the paper's 1444)"}
    # --- second screening round (after the first: regeneration only without the cap, only in the
    #     dynamic tissue, except smooth_4_N19 at fig3_I)
    smooth_8: {set: {cell_population_cap: never, density_smoothing_length: 8.0},
               note: "nu_a(X) alone on densities smoothed over 8 (8.4 PIC boxes)"}
    no_cap_N19: {set: {cell_population_cap: never, N_omega: 361},
                 note: "nu_a(X) alone on a 19 x 19 PIC grid, no smoothing (N_Omega = 361)"}
    hcap:     {set: {cell_population_cap: homeostasis},
               note: "cap at N_a during the homeostasis only, nu_a(X) alone after the cut"}
    hcap_smooth_4: {set: {cell_population_cap: homeostasis, density_smoothing_length: 4.0},
                    note: "cap during the homeostasis only, densities smoothed over 4"}
    hcap_smooth_8: {set: {cell_population_cap: homeostasis, density_smoothing_length: 8.0},
                    note: "cap during the homeostasis only, densities smoothed over 8"}
    # --- third round: rho_0 of g = |grad rho|/(rho + rho_0) (not in the paper; default 0.01) sets how
    #     far into the empty wound nu_f(X) fires, hence how fast diamonds fill it (docs/model.md §6.5)
    rho0_003: {set: {rho0: 0.03}, note: "rho_0 = 0.03 (cap as baseline)"}
    rho0_006: {set: {rho0: 0.06}, note: "rho_0 = 0.06 (cap as baseline)"}
    smooth_4_rho0_003: {set: {cell_population_cap: never, density_smoothing_length: 4.0, rho0: 0.03},
                        note: "smooth_4 with rho_0 = 0.03"}
    smooth_4_rho0_006: {set: {cell_population_cap: never, density_smoothing_length: 4.0, rho0: 0.06},
                        note: "smooth_4 with rho_0 = 0.06"}
    # --- the homeostasis protocol
    hom_80:   {set: {t_homeostasis: 80.0}, note: "homeostasis twice as long"}
    seeded:   {set: {homeostasis_start: seeded}, note: "N_a cells present from t = 0 and growing"}
    # --- the minimiser's convergence. Model version 3's default (baseline) is the converged minimiser
    #     (issue 12): L-BFGS to a relative KKT residual <= 0.01 at every step. The two variants below
    #     are model version 2's minimiser, the projected gradient stopped on the energy decrease (at a
    #     residual of ~0.1-0.5; docs/performance.md), and the same with a 10x tighter stall test.
    projected_gradient: {set: {solver_method: projected_gradient},
                         note: "model version 2's minimiser: projected gradient, energy-stall stop 1e-4"}
    energy_rtol_1e5: {set: {solver_method: projected_gradient, solver_energy_rtol: 1.0e-5},
                      note: "projected gradient, energy-stall test 10x tighter"}
    # (lbfgs without the population cap is not in the study: its ~700-cell homeostasis alone ran
    #  > 7 min per job and was stopped)
    # --- mechanics
    c1_1:     {set: {c1: 1.0}, note: "soft alignment of linked fibres"}
    c1_20:    {set: {c1: 20.0}, note: "stiff alignment of linked fibres"}
    W_constant: {set: {W_cell_law: constant}, note: "W~_k = W0 everywhere"}
    no_repel_linked: {set: {repel_linked: false}, note: "linked fibre pairs do not repel"}
    # --- the initial network
    link0_20: {set: {initial_link_fraction: 0.2}, note: "initial network linked at 20 % instead of 40 %"}
