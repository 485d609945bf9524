"""Geometry in rest space and its deformation: the mesh (``mesh``) and its loading
(``mesh_io``, re-exported by ``mesh``), the rest voxels (``voxelize``), the deformation
families (``deform``) and one pose of the voxel grid (``grid``).  Data flows on to
:mod:`nif_cl.rt`.

A function named like its module (``voxelize``) is not re-exported here, so that
``nif_cl.geometry.voxelize`` stays the module; the top level re-exports the function."""
from . import deform
from .deform import (Bend, Compose, Deformation, DeformationInverseError, Identity,
                     LinearBlendSkinning, Parameter, SineWave, Stretch, Taper, Twist,
                     deformation_from_json)
from .grid import DeformedGrid, InvertedVoxelsError
from .mesh import Mesh, MeshError, NormalizeTransform, load_mesh
from .topology import VoxelTopology
from .voxelize import VoxelGrid

__all__ = ["deform", "Deformation", "Identity", "Twist", "Bend", "Taper", "Stretch", "SineWave",
           "LinearBlendSkinning", "Compose", "Parameter", "DeformationInverseError",
           "deformation_from_json", "DeformedGrid", "InvertedVoxelsError", "Mesh", "MeshError",
           "NormalizeTransform", "load_mesh", "VoxelGrid"]
__all__ += ["VoxelTopology"]
