"""Face data: procedural faces, the scanner simulator, the Surrey Face Model loader."""
from .faces import (CONTROL_POINTS, FaceParameters, FacePopulation, FaceTopology, face_topology, face_vertices,
                    procedural_faces, random_parameters)
from .paths import data_dir, data_file
from .scanner import SimulatedScan, frontal_view, sampled_points, simulate_scan
from .sfm import IBUG_CONTROL_23, SurreyFaceModel, load_sfm
from .subdivision import Subdivision, midpoint_subdivision

__all__ = ["procedural_faces", "FacePopulation", "FaceParameters", "FaceTopology", "face_topology",
           "face_vertices", "random_parameters", "CONTROL_POINTS", "simulate_scan", "frontal_view", "SimulatedScan",
           "sampled_points", "load_sfm", "SurreyFaceModel", "IBUG_CONTROL_23", "midpoint_subdivision",
           "Subdivision", "data_dir", "data_file"]
