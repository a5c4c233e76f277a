# ecmfate: the calibration study -- named model variants over the paper's anchor cases.
#
#   snakemake calibration --cores 2                                   # this file is read by default
#   snakemake calibration --cores 2 --configfile config/calibration.yaml my-variants.yaml
#
# Outputs: results/calibration/<variant>/... (runs), results/calibration/runs.csv (one row per run and
# region), results/calibration/summary.csv (one row per variant and case) and
# results/calibration/summary.{pdf,png}. Nothing here touches the main grid's results.
# Each variant is a set of ecmfate.params.Params overrides (passed as `--set NAME=VALUE`); its runs
# live under its own name, so adding a variant plans only its own runs and renaming one reruns it.
# Variants that agree on every override the homeostasis reads share one homeostasis per tissue and
# seed (results/calibration/homeostasis/<those overrides>/...).
# The main config's `tissues` (chi_l, nu_d) and `model:` overrides apply; `base:` below comes next,
# then the variant's `set:`. Numbers must be YAML numbers (1.0e-3, not 1e-3).
#
# This is the second round (docs/model.md sec. 6.6): the diamonds' vertex links drawn with
# probability P_f (`diamond_links: P_f`) against the population rule (the cap in both phases, in the
# homeostasis only, never), the smoothing of the densities nu_a(X) reads and the PIC grid size. The
# first round (24 variants with the diamonds always linked; docs/model.md sec. 6.5) is this file at
# commit 6178ae9.

calibration:
  seeds: [1, 2, 3]
  screen: true          # true: every variant runs seeds[0] only, except the `confirm` variants
  confirm: [v10, pf_never_s2, pf_never_s4, pf_never_s8]   # the screen's best and version 10 (docs/model.md sec. 6.6)
  region: wound         # region of the quantifiers in the summary (wound | domain)
  base: {}              # overrides shared by every variant

  # The anchor cases: the four runs of Figs. 3-4, regular at P_f = 0 and moderate (0.25, 0.1); and
  # the regular tissue at slow insemination and P_f = 0.5, the other end of Fig. 5's P_f axis.
  cases:
    fig3_I:      {tissue: regular,  nu_f: 0.25, P_f: 0.2, nu_D: 0.5, figure: "Fig. 3 (I): regeneration"}
    fig3_II:     {tissue: regular,  nu_f: 2,    P_f: 0.5, nu_D: 0.5, figure: "Fig. 3 (II): scar"}
    fig4_I:      {tissue: dynamic,  nu_f: 0.25, P_f: 0.2, nu_D: 0.5, figure: "Fig. 4 (I): regeneration"}
    fig4_II:     {tissue: dynamic,  nu_f: 2,    P_f: 0.5, nu_D: 0.5, figure: "Fig. 4 (II): no scar"}
    regular_Pf0: {tissue: regular,  nu_f: 0.25, P_f: 0,   nu_D: 0.5, figure: "Fig. 5: unstructured at P_f = 0"}
    moderate_I:  {tissue: moderate, nu_f: 0.25, P_f: 0.1, nu_D: 0.5, figure: "Fig. 6: the only regeneration"}
    regular_Pf05: {tissue: regular, nu_f: 0.25, P_f: 0.5, nu_D: 0.5, figure: "Fig. 5: scar at large P_f"}

  variants:
    # Every variant names all three choices explicitly, so that it means the same whatever the defaults.
    # --- model version 10's defaults: every diamond's four vertex crossings linked at birth, the cap in
    #     both phases, the raw PIC densities
    v10: {set: {diamond_links: always, cell_population_cap: always, density_smoothing_length: 0.0},
          note: "model version 10: diamonds always linked, cell cap in both phases"}
    # --- the diamonds' vertex links with probability P_f ...
    pf:        {set: {diamond_links: P_f, cell_population_cap: always, density_smoothing_length: 0.0},
                note: "vertex links at P_f; cap in both phases"}
    # ... with the cap during the homeostasis only (N_a = 190 before the cut, nu_a(X) alone after it).
    # pf_hcap (the same without smoothing) was pruned after its first case: moderate_I overfilled to
    # N_E 4.42 (380 cells in the wound against 86 before; a 1045 s job).
    pf_hcap_s4: {set: {diamond_links: P_f, cell_population_cap: homeostasis, density_smoothing_length: 4.0},
                 note: "vertex links at P_f; cap before the cut only; densities smoothed over 4"}
    # ... with nu_a(X) alone in both phases, on smoothed densities (unsmoothed: ~650 cells, not run).
    # pf_never_s2 is model version 11's default.
    pf_never_s2: {set: {diamond_links: P_f, cell_population_cap: never, density_smoothing_length: 2.0},
                  note: "vertex links at P_f; nu_a(X) alone; smoothing 2 (model version 11)"}
    pf_never_s4: {set: {diamond_links: P_f, cell_population_cap: never, density_smoothing_length: 4.0},
                  note: "vertex links at P_f; nu_a(X) alone; smoothing 4"}
    pf_never_s8: {set: {diamond_links: P_f, cell_population_cap: never, density_smoothing_length: 8.0},
                  note: "vertex links at P_f; nu_a(X) alone; smoothing 8"}
    # ... on a 19 x 19 PIC grid (N_Omega = 361, not the paper's 1444)
    pf_never_N361: {set: {diamond_links: P_f, cell_population_cap: never, density_smoothing_length: 0.0,
                          N_omega: 361},
                    note: "vertex links at P_f; nu_a(X) alone; no smoothing; N_Omega 361"}
    pf_never_s4_N361: {set: {diamond_links: P_f, cell_population_cap: never, density_smoothing_length: 4.0,
                             N_omega: 361},
                       note: "vertex links at P_f; nu_a(X) alone; smoothing 4; N_Omega 361"}
    # --- the control of the lead: the same population rule with the diamonds always linked
    never_s4: {set: {diamond_links: always, cell_population_cap: never, density_smoothing_length: 4.0},
               note: "diamonds always linked; nu_a(X) alone; smoothing 4"}
