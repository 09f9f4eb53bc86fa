"""The synthetic city: layout on any city graph, procedural textures, a CPU renderer with exact occlusion,
query images with realistic appearance change, noisy reference metadata, and a resumable on-disk data set.

    from peng_geo.synth import generate_city, load_synth_city
    generate_city("runs/tiny", preset="tiny", seed=0)
    city = load_synth_city("runs/tiny")
    generate_city("runs/tiny-photos", preset="tiny", reference_photos=True)   # one perspective photo per node
    generate_city("runs/tiny-phone", preset="tiny", difficulty_name="phone")  # photos with phone-quality metadata
    generate_city("runs/tiny-drive", preset="tiny", n_drives=1, drive_length_m=80)   # + a drive: frames, odometry
    load_synth_city("runs/tiny-drive").drives[0].frames[3].odometry
"""
from peng_geo.synth.dataset import (PRESETS, DriveTruth, FrameTruth, NodeTruth, QueryTruth, SynthCity,
                                    generate_city, load_synth_city, make_plan)
from peng_geo.synth.drives import ODOMETRY_MODEL, OdometryModel
from peng_geo.synth.photos import PhotoOptions
from peng_geo.synth.queries import DIFFICULTIES, Difficulty

__all__ = ["DIFFICULTIES", "Difficulty", "DriveTruth", "FrameTruth", "NodeTruth", "ODOMETRY_MODEL", "OdometryModel",
           "PRESETS", "PhotoOptions", "QueryTruth", "SynthCity", "generate_city", "load_synth_city", "make_plan"]
