# Pipeline configuration. Validated against workflow/schemas/config.schema.yaml at start.
# Each variant is a set of overrides of `defaults`, stage by stage; every variant listed in
# `run_variants` runs, and every scenario runs for every variant and both controllers.

# --- raw data -------------------------------------------------------------------------------
# Path to the authors' G1.mat. Leave null to download it from raw_url. Either way the file is
# placed at data/raw/G1.mat and its sha256 must equal raw_sha256.
raw_mat: null
raw_url: https://github.com/CL2-UWaterloo/GP-MPC-of-Platooning/raw/6811f897403f1fe16d847abdb491bdf5e7155dcf/GP_training/G1.mat
raw_sha256: 630db2e3f957435eee62c32b7dab35e97feb4faa3eb5f36b26904814da8fae96

# The driver logs: data/raw/<name>/<S>_<driver>.csv plus dataset.json. source g1_mat converts
# G1.mat into that folder; source csv reads a folder you made (see README, "Your own data").
dataset:
  name: g1
  source: g1_mat
  train: [1_YN, 1_ZH, 2_ZH, 2_RZ, 3_ZH, 3_RZ]
  test: [1_RZ, 2_YN, 3_YN]          # the paper's Dataset 1, 2, 3

run_variants: [reference, consistent]

# --- stage parameters ------------------------------------------------------------------------
defaults:
  identify:
    model_dt_s: 0.25                # sample time of the ARX and the GP data (s)
    tf_source: fitted               # fitted: least squares on the mean profiles; reference: authors'
    profiles_from: all              # which logs make the driver-mean profiles: all | train
    reference_tf: {K: 1.0, Tz: 6.96, Tw: 4.76, gamma: 0.65, Td: 0.512}
    fit:
      bounds:
        K: [0.5, 1.5]
        Tz: [0.0, 20.0]
        Tw: [0.1, 20.0]
        gamma: [0.05, 2.0]
        Td: [0.0, 2.0]
      starts:                       # deterministic starts; the best fit is kept
        - {K: 1.0, Tz: 1.0, Tw: 2.0, gamma: 0.7, Td: 0.5}
        - {K: 1.0, Tz: 5.0, Tw: 5.0, gamma: 0.5, Td: 1.0}
        - {K: 1.0, Tz: 10.0, Tw: 8.0, gamma: 1.0, Td: 0.2}

variants:
  reference:                        # the published implementation's choices (REFERENCE.md sec. 2)
    identify:
      model_dt_s: 0.1
      tf_source: reference
  consistent:                       # the paper's equations with one clock (T = 0.25 s)
    identify:
      model_dt_s: 0.25
      tf_source: fitted
