"""The paper's Table 2 scenarios (MODEL.md section 4) as data."""

from __future__ import annotations

from .params import Scenario

SCENARIOS: dict[str, Scenario] = {
    "s30_025": Scenario(amp=0.030, freq=0.25),
    "s30_050": Scenario(amp=0.030, freq=0.50),
    "s50_025": Scenario(amp=0.050, freq=0.25),
    "s50_050": Scenario(amp=0.050, freq=0.50),
    # "double load": the truth mass doubles, the controllers keep the nominal mass.
    "s30_050_load": Scenario(amp=0.030, freq=0.50, mass_factor=2.0),
}

DESCRIPTIONS = {
    "s30_025": "30 mm 0.25 Hz",
    "s30_050": "30 mm 0.5 Hz",
    "s50_025": "50 mm 0.25 Hz",
    "s50_050": "50 mm 0.5 Hz",
    "s30_050_load": "30 mm 0.5 Hz + double load",
}

# Paper Table 2 (experimental): Error (peak-to-peak), MSE [mm^2], RMSE, Me, sigma [mm].
PAPER_TABLE2 = {
    ("s30_025", "pid"): (0.55, 0.0667, 0.2583, 0.3543, 0.2581),
    ("s30_025", "bsc"): (0.385, 0.0164, 0.1281, 0.2382, 0.1261),
    ("s30_025", "wfc"): (0.29, 0.0032, 0.0567, 0.1303, 0.0522),
    ("s30_050", "pid"): (0.7, 0.1877, 0.4332, 0.6158, 0.4326),
    ("s30_050", "bsc"): (0.45, 0.0482, 0.2195, 0.3296, 0.2180),
    ("s30_050", "wfc"): (0.3, 0.0094, 0.0968, 0.2246, 0.0832),
    ("s50_025", "pid"): (0.459, 0.1152, 0.3393, 0.4812, 0.3393),
    ("s50_025", "bsc"): (0.199, 0.0199, 0.1410, 0.1931, 0.1405),
    ("s50_025", "wfc"): (0.182, 0.0116, 0.1075, 0.1864, 0.0613),
    ("s50_050", "pid"): (0.98, 0.3768, 0.6138, 0.9111, 0.6146),
    ("s50_050", "bsc"): (0.50, 0.0824, 0.2870, 0.4042, 0.2862),
    ("s50_050", "wfc"): (0.37, 0.032, 0.1779, 0.2626, 0.1314),
    ("s30_050_load", "pid"): (0.85, 0.3043, 0.5517, 0.8854, 0.5543),
    ("s30_050_load", "bsc"): (0.45, 0.060, 0.2468, 0.4634, 0.2526),
    # w/FC row is missing in the source.
}
PAPER_COLUMNS = ("ptp_mm", "mse_mm2", "rmse_mm", "me_mm", "sigma_mm")
