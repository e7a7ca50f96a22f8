"""Config dataclasses of a run, one per component; defaults are the paper's settings, except
where this project goes beyond the paper (each such field says so): the preset `paper-faithful`
restores the paper's behaviour there.

`MapperConfig` is the resolved config written next to every run as `config.json` and the only
input later tools need. `load_config(path_or_dict)` merges a partial JSON over the defaults and
rejects unknown keys by name, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from pathlib import Path
from typing import Any

from kernels.spec import RENDERED_DEPTHS, ModelSpec
from kernels.host.losses import LossConfig as KernelLossWeights
from kernels.host.pointcloud import ObjectCloudConfig


@dataclasses.dataclass
class ModelConfig:
    """Sizes of each object's model (compile-time constants of the kernels)."""

    grid_levels: int = 3
    """L: grid levels; the embedding has L scalars."""
    grid_base_resolution: int = 16
    """N0: vertices per side of the coarsest level."""
    grid_scale: float = 1.5
    """gamma: growth of the vertices per side between levels (16, 24, 36)."""
    geometry_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the occupancy MLP."""
    color_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the colour MLP."""
    larger_base_resolutions: tuple[int, ...] = (32, 48)
    """Size classes (beyond the paper, which has one grid size for every object): the base
    resolutions of the classes above `grid_base_resolution`, ascending. A class differs from the
    smallest only in N0 (32 -> 32, 48, 72 vertices per side; 48 -> 48, 72, 108), so every class has
    the same MLPs and an object changing class keeps them. An object takes the smallest class whose
    finest cell over its bounding cube is at most `finest_cell_m` (the largest class if none is),
    and moves up, never down, when its box grows past its class (engine/size_classes.py).
    Empty: one class, the paper. docs/quality.md (Resolution by size) gives the measurement."""
    finest_cell_m: float = 0.01
    """Target side of the finest grid cell of an object, metres: chooses its size class (see
    `larger_base_resolutions`; no effect with one class)."""
    rendered_depth: str = "sample"
    """Where a sample's weight sits in the rendered depth: 'sample' (the paper) at the sample;
    'midpoint' between it and the previous sample (`kernels.spec.ModelSpec.rendered_depth`). With
    'sample', training puts surfaces about 1.4 mm in front of the measured depth on the tabletop
    demo (median along the measured rays), 'midpoint' 0.6 mm behind it; 'midpoint' gains 3
    points of CR@5mm there but loses 0.02 cm of seen accuracy, so the paper's stays the default
    (docs/quality.md, Seen accuracy)."""

    def spec(self, samples_per_ray: int, size_class: int = 0) -> ModelSpec:
        """The ModelSpec of size class `size_class` (0: the smallest, N0 = grid_base_resolution)."""
        base = (self.grid_base_resolution, *self.larger_base_resolutions)[size_class]
        return ModelSpec(grid_levels=self.grid_levels, grid_base_resolution=base,
                         grid_scale=self.grid_scale, geometry_hidden=tuple(self.geometry_hidden),
                         color_hidden=tuple(self.color_hidden), samples_per_ray=samples_per_ray,
                         rendered_depth=self.rendered_depth)

    def class_specs(self, samples_per_ray: int) -> tuple[ModelSpec, ...]:
        """The ModelSpec of every size class, smallest first."""
        return tuple(self.spec(samples_per_ray, c) for c in range(1 + len(self.larger_base_resolutions)))


@dataclasses.dataclass
class SamplingConfig:
    """Which pixels and depths supervise each object at each step."""

    rays_per_object: int = 9600
    """Rays per object per optimisation step."""
    keyframes_per_step: int = 6
    """Keyframes (incl. the latest frame) the rays of one object are drawn from at one step."""
    samples_per_ray: int = 14
    """Samples per ray: samples_per_ray - 1 near the surface, 1 in front of it."""
    surface_band_m: float = 0.05
    """3 sigma of the Gaussian around the measured depth, metres (0.10 for noisy real data)."""
    box_enlarge_frac: float = 0.1
    """The object's 2D box in a keyframe is enlarged by this fraction of its size on each side,
    so non-mask pixels around the object supervise the mask term."""
    box_enlarge_px: int = 4
    """Pixels added on each side of the 2D box on top of `box_enlarge_frac`."""
    near_limit_m: float = 0.01
    """No sample closer to the camera than this, metres."""
    other_objects_free_space_only: bool = True
    """Rays at pixels of another object sample only the space in front of its measured depth
    (less `other_object_margin_m`) for the mask term, instead of the paper's Gaussian about it,
    which also empties this object's occupancy behind the other object, where it may stand (the
    table under a mug, a neighbour's hidden side); beyond the paper (kernels/reference/sampler.py)."""
    other_object_margin_m: float = 0.01
    """How far in front of another object's measured depth those samples end, metres (depth noise)."""


@dataclasses.dataclass
class KeyframeConfig:
    """vMAP keyframe policy."""

    object_interval: int = 25
    """Every n-th frame in which an object is visible becomes one of its keyframes."""
    background_interval: int = 50
    """Keyframe interval of the background model."""
    buffer_size: int = 20
    """Keyframes kept per object; when full, a random one other than the first is replaced."""
    recent_frames: int = 2
    """Latest frames always available to an object's sampler, besides its keyframes."""


@dataclasses.dataclass
class LossConfig:
    """Weights of the per-ray losses (supplementary, volume rendering details)."""

    color_weight: float = 5.0
    """lambda_col."""
    mask_weight: float = 10.0
    """lambda_mask."""
    depth_variance_eps_m2: float = 1e-4
    """Added to the rendered depth variance before the square root of the depth loss, m^2."""

    def kernel(self):
        """These weights as the training kernels' runtime loss arguments."""
        return KernelLossWeights(color_weight=self.color_weight, mask_weight=self.mask_weight,
                                 depth_variance_epsilon=self.depth_variance_eps_m2)


@dataclasses.dataclass
class OptimConfig:
    """AdamW settings and the number of steps per frame."""

    steps_per_frame: int = 3
    """Optimisation steps of all objects together per input frame."""
    grid_lr: float = 5e-3
    """Learning rate of the feature grids."""
    mlp_lr: float = 3.5e-4
    """Learning rate of the MLPs."""
    weight_decay: float = 0.1
    """Decoupled weight decay of both groups."""
    beta1: float = 0.9
    """Adam first-moment decay."""
    beta2: float = 0.999
    """Adam second-moment decay."""
    eps: float = 1e-8
    """Adam epsilon."""
    budget: str = "uniform"
    """How a frame's steps are shared among objects (engine.budget): 'uniform' (the paper: every
    object takes steps_per_frame) or 'need' (the same total, steps_per_frame x the active objects,
    handed out to new, in-view and still-converging objects first)."""
    need_min_steps: int = 1
    """'need': steps every active object takes per frame (at most steps_per_frame)."""
    need_max_steps: int = 0
    """'need': most steps one object takes per frame (0: twice steps_per_frame)."""
    need_young_steps: int = 50
    """'need': an object with fewer steps than this so far comes first."""
    finish_min_steps: int = 100
    """When the stream ends, every object with fewer optimisation steps than this trains up to it
    (on its keyframes, in one launch per size class a step) before the final meshes (0 = off, the
    paper): an object created in the last frames is not meshed half-trained."""

    def adamw(self):
        """These settings as the AdamW kernel's hyper-parameters (one weight decay for both groups)."""
        from kernels.taichi.adamw import AdamWConfig  # function-local: see LossConfig.kernel

        return AdamWConfig(lr_grids=self.grid_lr, lr_mlps=self.mlp_lr, weight_decay_grids=self.weight_decay,
                           weight_decay_mlps=self.weight_decay, beta1=self.beta1, beta2=self.beta2, eps=self.eps)


@dataclasses.dataclass
class ObjectConfig:
    """Object lifecycle and bounding boxes (supplementary, "Bounding boxes")."""

    min_mask_pixels: int = 100
    """A frame counts for an object only if its mask has at least this many pixels."""
    min_growth_pixels: int = 0
    """Once an object exists, a frame counts for it (grows its cloud and box, makes it visible to
    the keyframe policy) with this many mask pixels (0: min_mask_pixels, the paper); partial,
    occluded views of a small object then still grow it."""
    min_accumulated_pixels: int = 500
    """An instance whose mask never reaches min_mask_pixels in a frame (small, far, mostly hidden)
    is created anyway once its mask pixels, summed over its frames of at least
    `min_sighting_pixels`, reach this many; it then counts on every such frame (0 = off, the
    paper: only a frame of min_mask_pixels creates an object)."""
    min_sighting_pixels: int = 20
    """Fewest mask pixels of a frame that add to that sum and count for an object so created
    (smaller specks are label noise)."""
    min_label_consistent_share: float = 0.2
    """An object whose confirmed voxels (seen in cloud_min_frames frames) keep their label under
    the label vote (`cloud_max_foreign_ratio`) in less than this share gets no mesh: the frames
    that see those places label them otherwise, so its masks were spurious (a wrong id on a blob
    of wall). Real objects keep 65-100 % on the presets (docs/quality.md); 0 = off."""
    box_margin_frac: float = 0.1
    """A grown box covers the new points plus this fraction of its extent."""
    voxel_size_m: float = 0.01
    """Voxel size of each object's low-resolution point cloud, metres."""
    reinitialise_on_growth: bool = False
    """Ablation: re-initialise grids when a box grows instead of resampling them."""
    pause_converged: bool = False
    """Stop optimising objects that are out of view and whose loss has converged."""
    pause_patience_frames: int = 20
    """Frames out of view with a stable loss before an object is paused."""
    pause_loss_range_frac: float = 0.01
    """The loss counts as stable when its range (max - min) over the patience window is at most
    this fraction of its mean magnitude."""
    cloud_max_voxels: int = 4096
    """Most voxels of one object's cloud (memory per object is fixed by it); the voxel doubles for
    an object whose cloud would exceed it."""
    cloud_edge_window_px: int = 2
    """Widest band of mask pixels behind the object's own depth edge that is dropped, pixels (0 =
    keep every pixel): a dilated or misaligned mask carries the depth of the surface behind."""
    cloud_edge_jump_m: float = 0.05
    """Depth step between adjacent same-id pixels that makes an edge, metres: the farther pixel
    starts a dropped band; a steady slope (surfaces seen at grazing angles) is kept."""
    cloud_edge_gap_px: int = 4
    """Pixels of the object without depth that the edge test looks across (0 = adjacent pixels
    only): sensors lose depth along edges, and a mask spilled past the silhouette then has no
    valid pixel of its object next to it (docs/quality.md, Boxes from grazing and split views)."""
    cloud_min_frames: int = 2
    """A voxel reaches the box only if seen in at least this many distinct frames."""
    cloud_min_neighbours: int = 1
    """A voxel reaches the box only if at least this many of its 26 neighbour voxels are occupied."""
    cloud_min_component_frac: float = 0.5
    """A voxel reaches the box only if its connected component has this fraction of the largest
    component's voxels or `cloud_min_component_area_m2` of surface."""
    cloud_min_component_area_m2: float = 0.02
    """Surface (voxels x voxel face area) that admits a component whatever its fraction, m^2 (0 =
    the fraction alone): a large part seen apart from the rest of the object (a chair's seat) is
    no stray."""
    cloud_max_foreign_ratio: float = 2.0
    """A voxel is disputed when the frames in which a pixel labelled otherwise (another object, the
    background) fell into it exceed this multiple of the frames that saw it under the object's id
    (0 = off); a disputed voxel shapes the box only within one voxel of the undisputed ones, and
    the 'observed' mesh region not at all: noisy masks that spill onto a neighbour in some frames
    are outvoted by the frames that label the place correctly (docs/quality.md, Noisy masks: the
    label vote)."""

    def cloud(self):
        """Settings of the objects' voxel clouds and boxes (kernels.warp.pointcloud)."""
        return ObjectCloudConfig(voxel_size=self.voxel_size_m, max_voxels=self.cloud_max_voxels,
                                 min_mask_pixels=self.min_mask_pixels, min_growth_pixels=self.min_growth_pixels,
                                 min_accumulated_pixels=self.min_accumulated_pixels,
                                 min_sighting_pixels=self.min_sighting_pixels,
                                 edge_window=self.cloud_edge_window_px,
                                 edge_jump=self.cloud_edge_jump_m, edge_gap=self.cloud_edge_gap_px,
                                 min_frames=self.cloud_min_frames,
                                 min_neighbours=self.cloud_min_neighbours, box_margin=self.box_margin_frac,
                                 min_component_fraction=self.cloud_min_component_frac,
                                 min_component_area=self.cloud_min_component_area_m2,
                                 max_foreign_ratio=self.cloud_max_foreign_ratio)


@dataclasses.dataclass
class BackgroundConfig:
    """The model of instance 0 (walls, floor, everything not an object)."""

    enabled: bool = True
    """Reconstruct the background at all."""
    model: str = "grid"
    """'grid': the object model with a larger grid (grid_* below, the objects' MLPs); 'mlp':
    vMAP's background, an MLP on a sin/cos positional encoding of the point (mlp_* below). The
    README (Online mapping) gives the measurement behind the default."""
    grid_base_resolution: int = 32
    """model 'grid': coarsest grid level of the (room-sized) background grid."""
    grid_levels: int = 4
    """model 'grid': levels of the background grid."""
    mlp_frequencies: int = 6
    """model 'mlp': octaves of the encoding, sin/cos(2^k pi u) for k < n with u the point in
    [-1, 1]^3 over the first box (vMAP: 2^0 .. 2^5)."""
    mlp_geometry_hidden: tuple[int, ...] = (128, 128, 128, 128)
    """model 'mlp': hidden widths of the occupancy MLP (vMAP: 4 layers of 128)."""
    mlp_color_hidden: tuple[int, ...] = (128, 128)
    """model 'mlp': hidden widths of the colour MLP (vMAP's 128-wide colour layer, on a 128 layer
    of its own in place of vMAP's shared trunk)."""
    rays: int = 9600
    """Rays per step of the background model."""
    cloud_voxel_size_m: float = 0.05
    """Voxel of the background's point cloud, metres (its box grows by the objects' rule from this
    coarser, room-sized cloud; the other cloud settings are the objects')."""
    cloud_max_voxels: int = 65536
    """Most voxels of the background's cloud."""

    def spec(self, object_spec: ModelSpec) -> ModelSpec:
        """The background's ModelSpec: the objects' one with this config's encoding and sizes."""
        if self.model == "mlp":
            return dataclasses.replace(object_spec, encoding="frequency", frequencies=self.mlp_frequencies,
                                       geometry_hidden=tuple(self.mlp_geometry_hidden),
                                       color_hidden=tuple(self.mlp_color_hidden))
        return dataclasses.replace(object_spec, grid_levels=self.grid_levels,
                                   grid_base_resolution=self.grid_base_resolution)

    def cloud(self, objects: ObjectConfig):
        """Settings of the background's voxel cloud: the objects' with this coarser voxel and capacity,
        without the label vote (its one id is everything that is not an object, and the objects
        standing on it would outvote the floor beneath them) and without creation by summed
        sightings (the background is in view from the first frames)."""
        return dataclasses.replace(objects.cloud(), voxel_size=self.cloud_voxel_size_m,
                                   max_voxels=self.cloud_max_voxels, max_foreign_ratio=0.0,
                                   min_accumulated_pixels=0)


@dataclasses.dataclass
class PreprocessConfig:
    """Depth and mask clean-up for noisy data (supplementary, ScanNet); off for synthetic data."""

    depth_sigma_filter: bool = False
    """Drop object depths outside mean +- alpha * std of the object's depths in the frame."""
    depth_sigma_alpha: float = 1.5
    """alpha of the filter above."""
    depth_histogram_filter: bool = False
    """Keep only depth histogram bins holding at least `histogram_min_frac` of an object's points."""
    histogram_bins: int = 15
    """Bins of the depth histogram over [0, histogram_max_depth_m]."""
    histogram_max_depth_m: float = 6.0
    """Upper end of the depth histogram, metres."""
    histogram_min_frac: float = 0.05
    """Minimum fraction of an object's points for a bin to be kept."""
    mask_erosion_px: int = 0
    """Erode every object mask by this many pixels (0 = off)."""


@dataclasses.dataclass
class MeshingConfig:
    """Mesh extraction."""

    voxel_size_m: float = 0.005
    """Lattice spacing of marching cubes, metres."""
    every_n_frames: int = 0
    """Also extract meshes every n frames during the run (0 = only at the end)."""
    max_lattice_side: int = 256
    """Cap on lattice vertices per side per object (coarser spacing for big objects)."""
    background_voxel_size_m: float = 0.02
    """Lattice spacing of the background (room-sized) mesh, metres."""
    background_max_lattice_side: int = 128
    """Cap on background lattice vertices per side (128^3 = 2 M occupancy queries)."""
    clip_region: str = "box"
    """What of an object's bounding cube is meshed (beyond the paper, which meshes the whole cube
    its grids span: 'cube'). 'box' (default): the object's box, the surface cut open at its faces;
    the model was never supervised outside it, and what it holds there (a slab of the table under
    a banana) is spurious. 'observed': the box grown to cover every voxel of the object's cloud
    seen in `objects.cloud_min_frames` frames without the label vote's objection, plus
    `objects.box_margin_frac`: it was the default while the box kept only the cloud's largest
    components and so missed real parts (a table's legs); since the component-area rule the box
    holds them, and the stray voxels that 'observed' takes in on noisy frames mesh floaters far
    outside the object (docs/quality.md, Mesh extraction)."""
    close_cuts: bool = False
    """Close a clipped mesh at the clip region's faces (a cap wherever the model is occupied
    there) instead of leaving the cut open."""
    clip_margin_m: float = 0.0
    """Margin added on every side of the clip region ('box', 'observed'), metres: boxes can miss
    thin parts of an object that the model still completes (a mug's handle)."""
    min_component_area_frac: float = 0.0
    """Drop each connected piece of an object's mesh whose area is below this fraction of its
    largest piece's (0 = keep all, the paper's and the default). Before free-space carving, 0.01
    dropped floaters (the tabletop table's seen accuracy 1.53 -> 1.24 cm); with carving on, the
    floaters are carved and the rule only drops real parts that come out detached: on noisy frames
    a chair's leg pieces (the tabletop's seen completion 0.55 -> 0.64 cm with 0.01), on the clean
    room 0.27 -> 0.29 cm (docs/quality.md, Mesh extraction)."""
    carve_free_space: bool = True
    """Before marching cubes, empty every lattice node that the object's keyframe depth saw
    through (beyond the paper): a surface cannot stand where a camera saw past it. On the
    tabletop demo seen accuracy 0.37 -> 0.28 cm, seen completion 0.28 -> 0.26 cm
    (docs/quality.md, direction 1)."""
    free_space_tolerance_m: float = 0.01
    """A node counts as seen through only if it lies this far in front of the measured depth,
    metres (depth noise, lattice spacing and pose error must stay under it; the demo: 0.005, 0.01,
    0.02, 0.03 give seen accuracy 0.274, 0.278, 0.289, 0.293 cm). Raise it for noisy sensors."""
    free_space_window_px: int = 1
    """The measured depth compared with is the smallest valid one within this many pixels of the
    node's pixel, so nodes at silhouettes are not emptied by the background behind them (0 on the
    demo: seen accuracy 0.24 cm but seen completion 0.26 -> 0.28 cm: real surface cut at edges)."""
    free_space_min_views: int = 1
    """Keyframes that must have seen through a node before it is emptied."""
    refine_to_depth: bool = True
    """After marching cubes, move every vertex that the object's keyframes show (facing the
    camera, on the object's own mask, within `refine_max_shift_m` of the measured surface) along
    its normal onto the measured depth, by the mean point-to-plane residual over those keyframes
    (beyond the paper; engine/depth_refinement.py, docs/quality.md)."""
    refine_max_shift_m: float = 0.01
    """Largest residual a keyframe may contribute to a vertex's shift, metres (so also the most a
    vertex moves, and how far a mesh cut at its clip region may come to lie outside it)."""
    refine_min_cos: float = 0.2
    """Smallest cosine between a vertex's normal and its direction to the camera for a keyframe to
    count (grazing views measure depth poorly)."""
    cut_at_support: bool = True
    """Empty every object's occupancy below the horizontal surface it rests on, measured in its
    keyframes (the table top under a mug, the floor under a chair; engine/support.py), so its mesh
    closes on that surface instead of reaching under it or stopping open at its box (beyond the
    paper)."""
    support_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World up (the world frame's convention, docs/conventions.md): supports are horizontal."""
    support_band_m: float = 0.02
    """A support must lie within this height of the object's lowest own depth points, metres."""
    support_contact_m: float = 0.02
    """Depth points of other labels count as touching the object within this distance of one of
    its own points, metres."""
    support_min_points: int = 20
    """Fewest touching points at one height (over all keyframes) for a support."""
    support_min_peak_frac: float = 0.5
    """Smallest share of the touching points that must lie at that height (side contacts and
    occluders spread over heights)."""
    mirror_symmetry: bool = True
    """Complete what no keyframe shows of an object from what they show, by the object's mirror
    symmetry (beyond the paper; engine/symmetry.py): vertical planes that map the object's observed
    points onto each other (`mirror_min_support`) and put no surface where keyframe depth saw free
    space (`mirror_max_contradiction`); lattice nodes no keyframe observes then take the occupancy
    of their observed mirror images before marching cubes. On the tabletop demo whole CR@1cm 79.0
    -> 85.1 % (the table 54.3 -> 75.6 %), on the room 32.1 -> 34.2 % (docs/quality.md, Mirror
    symmetry)."""
    mirror_max_planes: int = 2
    """Mirror planes kept per object at most (the second perpendicular to the first)."""
    mirror_min_support: float = 0.5
    """Smallest share of an object's observed points whose mirror image lies within
    `mirror_support_voxels` of an observed point, for a plane to be kept."""
    mirror_max_contradiction: float = 0.05
    """Largest share of the mirror images that keyframe depth saw through (free-space rule of
    `free_space_tolerance_m`, `free_space_window_px`), above the share of the observed points
    themselves that it saw through (the sensor's noise floor), for a plane to be kept."""
    mirror_support_voxels: float = 1.5
    """Distance within which a mirror image supports a plane, in voxels of the object's cloud
    (`objects.voxel_size_m`, larger for objects whose cloud outgrew its voxel budget)."""
    mirror_angle_step_deg: float = 5.0
    """Step of the search over the plane normal's direction, degrees (halved around the best
    planes)."""
    mirror_observed_tau_m: float = 0.02
    """A lattice node within this distance behind a keyframe's measured depth (or in front of it)
    is observed and keeps the model's occupancy, metres (the evaluation's seen tau)."""
    mirror_min_points: int = 50
    """Fewest observed cloud points for a symmetry search (fewer: no plane)."""
    report_min_training_steps: int = 40
    """An object that ends without a mesh after fewer optimisation steps than this is reported as
    created too late (objects.json, the run summary) rather than as a model with no surface; it
    changes only the wording of that report."""


@dataclasses.dataclass
class CheckpointConfig:
    """Periodic state snapshots, so a killed run can resume."""

    every_n_frames: int = 50
    """Write a checkpoint every n frames (0 = never)."""


@dataclasses.dataclass(frozen=True)
class DescriptorConfig:
    """Handcrafted retrieval descriptor (engine.library.descriptor); any change changes
    `descriptor_kind`, so stored entries of another configuration are never compared with new queries."""

    crop_size: int = 64
    """Side of the square crop the object is resized to, pixels."""
    crop_margin: float = 0.1
    """Margin added on each side of the mask's bounding square, fraction of its side."""
    background: tuple[float, float, float] = (0.5, 0.5, 0.5)
    """RGB in [0, 1] that replaces every pixel outside the mask."""
    min_mask_pixels: int = 16
    """Masks with fewer pixels are rejected (nothing to describe)."""
    hue_bins: int = 12
    """Circular hue bins of the colour histogram."""
    saturation_bins: int = 3
    """Saturation bins of the colour histogram."""
    value_bins: int = 3
    """Value (brightness) bins of the colour histogram."""
    orientation_bins: int = 9
    """Unsigned gradient-orientation bins over [0, 180) degrees."""
    gradient_grid: int = 2
    """The crop is split into gradient_grid x gradient_grid cells, each with its own orientation histogram."""
    radial_bins: int = 8
    """Bins of the centroid-distance distribution over [0, 2] RMS radii."""
    colour_weight: float = 1.0
    """Weight of the colour block before the final normalisation."""
    gradient_weight: float = 0.5
    """Weight of the gradient block."""
    shape_weight: float = 0.5
    """Weight of the mask-shape block."""


@dataclasses.dataclass(frozen=True)
class RegistrationConfig:
    """Registration and validation of a library entry against a view (engine.library.registration);
    distances are in voxels of the entry's cloud."""

    normal_radius_voxels: float = 2.5
    """Radius of the normal estimation neighbourhood, voxels."""
    normal_max_neighbours: int = 33
    """Neighbours at most for a normal."""
    feature_radius_voxels: float = 5.0
    """Radius of the FPFH neighbourhood of new library clouds, voxels (registration uses the radius
    stored with the entry)."""
    max_neighbours: int = 100
    """Neighbours at most for an FPFH feature."""
    ransac_distance_voxels: float = 1.5
    """RANSAC inlier distance, voxels."""
    ransac_edge_length_ratio: float = 0.9
    """RANSAC rejects a correspondence triple whose edge lengths in the two clouds differ by more
    than this ratio (open3d's edge-length checker)."""
    ransac_iterations: int = 50_000
    """RANSAC iterations at most."""
    ransac_confidence: float = 0.999
    """RANSAC stops early at this confidence."""
    ransac_restarts: int = 4
    """RANSAC runs at most (seeds seed, seed + 1, ...), until one yields a validated pose whose
    fractions reach `settled_score`: partial views of large objects (a table seen from close by)
    often need a second or third draw."""
    settled_score: float = 2.97
    """fitness + in-mask + not-in-front (each <= 1) of a validated pose that needs no further
    RANSAC draw (a mug validated at 2.93 with its handle 107 degrees off: keep drawing)."""
    spin_starts: int = 8
    """ICP starts per RANSAC pose: the pose spun about the object-frame z axis (up, for meshes and for
    gravity-aligned run frames) through the cloud centroid in equal steps; near-rotationally
    symmetric objects (mugs, bottles) often leave RANSAC with the wrong yaw. 1 = RANSAC pose only."""
    flip_starts: bool = True
    """Also start ICP from each spin turned upside down (a half turn about object x): the visible
    side of a cup or bowl fits both ways up, and only the reprojection check tells them apart."""
    icp_distances_voxels: tuple[float, ...] = (2.0, 1.0, 0.5)
    """Correspondence distances of successive point-to-plane ICP stages, voxels."""
    icp_distance_voxels: float = 1.5
    """Correspondence distance of the validation fitness, voxels."""
    icp_iterations: int = 60
    """Point-to-plane ICP iterations at most."""
    min_view_points: int = 30
    """Fewer downsampled current-view points than this: no registration attempted."""
    min_fitness: float = 0.8
    """Fraction of current-view points within icp_distance of the entry cloud (paper: 0.8)."""
    min_in_mask: float = 0.9
    """Fraction of checked entry points that must reproject into the mask (paper: 90 %)."""
    min_not_in_front: float = 0.9
    """Fraction of checked entry points that must not lie in front of the measured depth (paper: 90 %)."""
    depth_tolerance: float = 0.02
    """Metres a point may lie in front of the measured depth (paper: 2 cm)."""
    mask_window: int = 1
    """Mask tolerance of the reprojection check, pixels."""
    min_checked_points: int = 30
    """Fewer visible, observable entry points than this: validation fails (no evidence)."""
    hidden_point_radius_factor: float = 100.0
    """Hidden point removal radius = this x the distance from the camera to the farthest point."""
    seed: int = 0
    """Seed of open3d's RANSAC. Poses then repeat up to the last bits (~1e-16 measured): open3d's
    parallel reductions do not fix their summation order."""


@dataclasses.dataclass
class PriorConfig:
    """Object priors from a library (paper §3.2): retrieval, registration, initialisation, synthesis."""

    library: str = ""
    """Library folder (tools/build_library.py); empty = no priors, every object starts from scratch."""
    mode: str = "auto"
    """'auto': descriptor retrieval + FPFH/RANSAC/ICP registration validated by reprojection;
    'gt': the entry and pose come from the dataset's ground truth (scene.json), for ablations."""
    top_k: int = 3
    """Library entries of the object's category registered per attempt, best similarity first."""
    similarity_threshold: float = 0.85
    """Minimum cosine similarity of a retrieved entry (engine.library.descriptor.DEFAULT_THRESHOLD)."""
    truncated_similarity_threshold: float = 0.6
    """The threshold when the object's mask touches the image border: a crop of part of an object
    (a table seen from close by) describes it poorly (the smoke scene's table: 0.69-0.76 against
    its own entry, <= 0.35 against the other objects), so registration's validation carries the
    decision."""
    max_attempts: int = 5
    """Retrieval + registration attempts per object (at creation, then at each box growth) before
    it is left to train from scratch."""
    retry_pixel_factor: float = 1.5
    """An object is also retried when its mask has this many times the pixels of the view of its
    last attempt (boxes that held the whole object from the start never grow)."""
    retry_interval_frames: int = 10
    """An object whose last attempt is this many frames old is retried with the current view."""
    attempts_per_frame: int = 1
    """Objects retrieved and registered in one frame; others wait for a later frame, so a frame
    stalls by at most this many registrations (measured in README, Object library)."""
    freeze_mlps: bool = True
    """Freeze the MLPs of an initialised object (paper: the reused decoders stay fixed)."""
    freeze_grids: bool = False
    """Also freeze its grids: with freeze_mlps, the 'fixed models' rows of the paper's Table 2."""
    keyframe_synthesis: bool = True
    """Half of an initialised object's keyframes per step are views rendered from the retrieved
    model at the entry's stored keyframe poses, so parts unseen in this video are kept."""
    synthesis_views: int = 12
    """Stored keyframe poses (spread over the entry's) rendered into synthetic keyframes."""
    synthesis_fraction: float = 0.5
    """Fraction of an initialised object's keyframes per step drawn from its synthetic ones."""
    synthesis_min_opacity: float = 0.5
    """A synthetic pixel belongs to the object where the rendered opacity reaches this."""
    descriptor: DescriptorConfig = dataclasses.field(default_factory=DescriptorConfig)
    """Retrieval descriptor of the object crops ('auto' mode); it must be the one the library's
    entries were described with (entries of another descriptor kind are skipped)."""
    registration: RegistrationConfig = dataclasses.field(default_factory=RegistrationConfig)
    """Registration and validation of retrieved entries ('auto' mode)."""


@dataclasses.dataclass(frozen=True)
class TSDFConfig:
    """The object-level TSDF baseline (method 'tsdf', engine.baselines.tsdf)."""

    object_voxel_m: float = 0.005
    """Object voxel size, metres (paper: 5 mm object grids)."""
    object_sdf_trunc_m: float = 0.02
    """Object truncation distance, metres (4 voxels: thin parts survive, depth noise is averaged)."""
    background_voxel_m: float = 0.02
    """Background voxel size, metres (coarser: the background is not what the metrics target)."""
    background_sdf_trunc_m: float = 0.08
    """Background truncation distance, metres (4 voxels)."""
    depth_max_m: float = 6.0
    """Depth beyond this is ignored, metres (ScanNet depth is unreliable past ~6 m)."""
    box_margin_m: float = 0.02
    """Margin added to each known object box on every side, metres."""
    integrate_background: bool = True
    """Also fuse the background volume (scene.ply)."""
    block_resolution: int = 8
    """Voxels per block side of the voxel-block grids."""
    min_weight: float = 0.5
    """Marching cubes runs on voxels observed with at least this weight (0.5: seen once; Open3D's
    default 3 would drop parts seen in fewer than 3 frames; no other mesh post-processing)."""
    device: str = "CPU:0"
    """Open3D device of the volumes ('CPU:0' or 'CUDA:0')."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type in ("float", float) and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"TSDFConfig.{field.name} must be a finite non-negative number, got {value!r}")
        for name in ("object_voxel_m", "object_sdf_trunc_m", "background_voxel_m", "background_sdf_trunc_m",
                     "depth_max_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TSDFConfig.{name} must be positive, got {getattr(self, name)}")


@dataclasses.dataclass
class MapperConfig:
    """Everything a run needs besides its input, for every method (`tsdf` is the TSDF baseline's
    section, the rest the neural mapper's); saved as the run's config.json."""

    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    keyframes: KeyframeConfig = dataclasses.field(default_factory=KeyframeConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    objects: ObjectConfig = dataclasses.field(default_factory=ObjectConfig)
    background: BackgroundConfig = dataclasses.field(default_factory=BackgroundConfig)
    preprocess: PreprocessConfig = dataclasses.field(default_factory=PreprocessConfig)
    meshing: MeshingConfig = dataclasses.field(default_factory=MeshingConfig)
    checkpoint: CheckpointConfig = dataclasses.field(default_factory=CheckpointConfig)
    priors: PriorConfig = dataclasses.field(default_factory=PriorConfig)
    tsdf: TSDFConfig = dataclasses.field(default_factory=TSDFConfig)
    seed: int = 0
    """Seed of every random draw of the run."""
    backend: str = "cpu"
    """'cpu' (Taichi x64, Warp cpu) or 'gpu' (Taichi CUDA, Warp cuda:0)."""
    dtype: str = "f32"
    """Float type of the model kernels: 'f32' (production) or 'f64' (tests)."""


PRESETS: dict[str, dict[str, Any]] = {
    # Reduced settings for the 2-core CPU demo. Fewer rays and steps per frame, so the learning
    # rates are raised (x4 grids, x6 MLPs) to converge in the frames a short demo has; every other
    # value stays the paper's (meshes too: the 5 mm lattice, which a 1 cm one undercut by 0.3-1.0
    # points of CR@1cm and, with sensor noise, 0.1 cm of seen completion; docs/quality.md).
    "fast": {
        "sampling": {"rays_per_object": 1024, "keyframes_per_step": 4},
        "keyframes": {"object_interval": 10, "background_interval": 20},
        "optim": {"steps_per_frame": 2, "grid_lr": 0.02, "mlp_lr": 0.002},
        "background": {"rays": 1024, "grid_base_resolution": 16, "grid_levels": 3},
    },
    "paper": {},
    # The paper's behaviour wherever this project goes beyond it (issue 13), so its numbers can be
    # reproduced: one entry per extension. Combine with another preset: "fast+paper-faithful".
    "paper-faithful": {
        "meshing": {"clip_region": "cube", "carve_free_space": False, "refine_to_depth": False,
                    "cut_at_support": False, "mirror_symmetry": False},
        "model": {"larger_base_resolutions": []},
        "objects": {"min_accumulated_pixels": 0, "min_label_consistent_share": 0.0},
        "optim": {"finish_min_steps": 0},
        "sampling": {"other_objects_free_space_only": False},
    },
}


BACKGROUND_MODELS = ("grid", "mlp")
"""Values of background.model."""
CLIP_REGIONS = ("cube", "box", "observed")
"""Values of meshing.clip_region."""
BUDGETS = ("uniform", "need")
"""Values of optim.budget (engine.budget)."""


class ConfigError(ValueError):
    """A config file or dict names an unknown field or holds a value of the wrong type."""


def to_dict(config) -> dict[str, Any]:
    return dataclasses.asdict(config)


def _merge(cls, base, overrides: dict[str, Any], where: str):
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where}: expected an object, got {type(overrides).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {field.name for field in dataclasses.fields(cls)}
    values = {}
    for key, value in overrides.items():
        if key not in fields:
            raise ConfigError(f"{where}.{key}: unknown field (valid: {', '.join(sorted(fields))})")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            values[key] = _merge(type(current), current, value, f"{where}.{key}")
        else:
            values[key] = _coerce(hints[key], value, f"{where}.{key}")
    try:
        return dataclasses.replace(base, **values)
    except ValueError as error:  # a section's own checks (__post_init__)
        raise ConfigError(f"{where}: {error}") from None


def _coerce(hint, value, where: str):
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        items = typing.get_args(hint)
        if len(items) == 2 and items[1] is Ellipsis:
            items = (items[0],) * len(value)
        elif len(items) != len(value):
            raise ConfigError(f"{where}: expected a list of {len(items)} values, got {value!r}")
        return tuple(_coerce(item, v, f"{where}[{i}]") for i, (item, v) in enumerate(zip(items, value)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if hint is int and float(value) != int(value):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return hint(value)
    if hint is str and not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def load_config(source: str | os.PathLike | dict | None = None, preset: str | None = None,
                **overrides) -> MapperConfig:
    """Defaults, then a named preset (or several joined by '+', applied left to right: 'fast+paper-faithful'),
    then a JSON file or dict, then keyword overrides."""
    config = MapperConfig()
    for name in preset.split("+") if preset else ():
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r} (valid: {', '.join(PRESETS)}, or several joined by '+')")
        config = _merge(MapperConfig, config, PRESETS[name], f"preset {name}")
    if source is not None:
        where = "config"
        if not isinstance(source, dict):
            where = str(source)
            try:
                source = json.loads(Path(source).read_text())
            except FileNotFoundError as error:
                raise ConfigError(f"{where}: file not found") from error
            except json.JSONDecodeError as error:
                raise ConfigError(f"{where}: not valid JSON ({error})") from error
            except (OSError, UnicodeDecodeError) as error:
                raise ConfigError(f"{where}: cannot read ({getattr(error, 'strerror', None) or error})") from error
            if isinstance(source, dict):
                source = source.get("mapper", source)
        config = _merge(MapperConfig, config, source, where)
    if overrides:
        config = _merge(MapperConfig, config, overrides, "overrides")
    validate(config)
    return config


def validate(config: MapperConfig) -> None:
    if config.backend not in ("cpu", "gpu"):
        raise ConfigError(f"backend: must be 'cpu' or 'gpu', got {config.backend!r}")
    if config.dtype not in ("f32", "f64"):
        raise ConfigError(f"dtype: must be 'f32' or 'f64', got {config.dtype!r}")
    positive = {
        "sampling.rays_per_object": config.sampling.rays_per_object,
        "sampling.keyframes_per_step": config.sampling.keyframes_per_step,
        "sampling.samples_per_ray": config.sampling.samples_per_ray - 1,
        "sampling.surface_band_m": config.sampling.surface_band_m,
        "keyframes.object_interval": config.keyframes.object_interval,
        "keyframes.background_interval": config.keyframes.background_interval,
        "keyframes.buffer_size": config.keyframes.buffer_size,
        "optim.steps_per_frame": config.optim.steps_per_frame,
        "objects.min_mask_pixels": config.objects.min_mask_pixels,
        "objects.min_sighting_pixels": config.objects.min_sighting_pixels,
        "objects.voxel_size_m": config.objects.voxel_size_m,
        "meshing.voxel_size_m": config.meshing.voxel_size_m,
        "objects.cloud_max_voxels": config.objects.cloud_max_voxels,
        "objects.cloud_edge_jump_m": config.objects.cloud_edge_jump_m,
        "objects.cloud_min_frames": config.objects.cloud_min_frames,
        "background.cloud_voxel_size_m": config.background.cloud_voxel_size_m,
        "background.cloud_max_voxels": config.background.cloud_max_voxels,
        "meshing.support_band_m": config.meshing.support_band_m,
        "meshing.support_contact_m": config.meshing.support_contact_m,
        "meshing.support_min_points": config.meshing.support_min_points,
        "meshing.support_min_peak_frac": config.meshing.support_min_peak_frac,
    }
    background = config.background
    if background.model not in BACKGROUND_MODELS:
        raise ConfigError(f"background.model: must be one of {', '.join(BACKGROUND_MODELS)}, got {background.model!r}")
    positive["background.rays"] = background.rays
    if background.model == "mlp":
        positive["background.mlp_frequencies"] = background.mlp_frequencies
        for field in ("mlp_geometry_hidden", "mlp_color_hidden"):
            widths = getattr(background, field)
            positive[f"background.{field} (layers)"] = len(widths)
            positive.update({f"background.{field}[{i}]": width for i, width in enumerate(widths)})
    else:
        positive["background.grid_levels"] = background.grid_levels
    model = config.model
    positive["model.finest_cell_m"] = model.finest_cell_m
    bases = (model.grid_base_resolution, *model.larger_base_resolutions)
    if any(later <= earlier for earlier, later in zip(bases, bases[1:])):
        raise ConfigError(f"model.larger_base_resolutions: must be ascending and above model.grid_base_resolution "
                          f"({model.grid_base_resolution}), got {list(model.larger_base_resolutions)}")
    for name, value in positive.items():
        if value <= 0:
            raise ConfigError(f"{name}: must be positive, got {value}")
    for name, value in (("checkpoint.every_n_frames", config.checkpoint.every_n_frames),
                        ("meshing.every_n_frames", config.meshing.every_n_frames)):
        if value < 0:
            raise ConfigError(f"{name}: must be 0 (never) or a positive number of frames, got {value}")
    if not config.meshing.clip_margin_m >= 0:
        raise ConfigError(f"meshing.clip_margin_m: must be at least 0, got {config.meshing.clip_margin_m}")
    if not 0.0 <= config.objects.min_label_consistent_share <= 1.0:
        raise ConfigError(f"objects.min_label_consistent_share: must lie in [0, 1], got "
                          f"{config.objects.min_label_consistent_share}")
    if config.objects.min_accumulated_pixels < 0:
        raise ConfigError(f"objects.min_accumulated_pixels: must be 0 (off) or a number of pixels, got "
                          f"{config.objects.min_accumulated_pixels}")
    if config.objects.min_growth_pixels < 0:
        raise ConfigError(f"objects.min_growth_pixels: must be 0 (min_mask_pixels) or a number of pixels, got "
                          f"{config.objects.min_growth_pixels}")
    if not config.meshing.free_space_tolerance_m >= 0:
        raise ConfigError(f"meshing.free_space_tolerance_m: must be at least 0, got "
                          f"{config.meshing.free_space_tolerance_m}")
    if config.meshing.free_space_window_px < 0:
        raise ConfigError(f"meshing.free_space_window_px: must be at least 0, got {config.meshing.free_space_window_px}")
    if not config.meshing.refine_max_shift_m >= 0:
        raise ConfigError(f"meshing.refine_max_shift_m: must be at least 0, got {config.meshing.refine_max_shift_m}")
    if not -1.0 <= config.meshing.refine_min_cos <= 1.0:
        raise ConfigError(f"meshing.refine_min_cos: must lie in [-1, 1], got {config.meshing.refine_min_cos}")
    if config.meshing.free_space_min_views < 1:
        raise ConfigError(f"meshing.free_space_min_views: must be at least 1, got {config.meshing.free_space_min_views}")
    meshing = config.meshing
    if meshing.mirror_max_planes not in (0, 1, 2):
        raise ConfigError(f"meshing.mirror_max_planes: must be 0, 1 or 2, got {meshing.mirror_max_planes}")
    for name in ("mirror_min_support", "mirror_max_contradiction"):
        if not 0.0 <= getattr(meshing, name) <= 1.0:
            raise ConfigError(f"meshing.{name}: must lie in [0, 1], got {getattr(meshing, name)}")
    for name in ("mirror_support_voxels", "mirror_angle_step_deg"):
        if not getattr(meshing, name) > 0:
            raise ConfigError(f"meshing.{name}: must be above 0, got {getattr(meshing, name)}")
    if not meshing.mirror_observed_tau_m >= 0:
        raise ConfigError(f"meshing.mirror_observed_tau_m: must be at least 0, got {meshing.mirror_observed_tau_m}")
    if meshing.mirror_min_points < 1:
        raise ConfigError(f"meshing.mirror_min_points: must be at least 1, got {meshing.mirror_min_points}")
    if config.meshing.report_min_training_steps < 0:
        raise ConfigError(f"meshing.report_min_training_steps: must be at least 0, got "
                          f"{config.meshing.report_min_training_steps}")
    if model.rendered_depth not in RENDERED_DEPTHS:
        raise ConfigError(f"model.rendered_depth: must be one of {', '.join(RENDERED_DEPTHS)}, got "
                          f"{model.rendered_depth!r}")
    if not config.sampling.other_object_margin_m >= 0:
        raise ConfigError(f"sampling.other_object_margin_m: must be at least 0, got {config.sampling.other_object_margin_m}")
    if not math.hypot(*config.meshing.support_up) > 0:
        raise ConfigError(f"meshing.support_up: must be a non-zero direction, got {list(config.meshing.support_up)}")
    if not config.meshing.support_min_peak_frac <= 1:
        raise ConfigError(f"meshing.support_min_peak_frac: must be at most 1, got {config.meshing.support_min_peak_frac}")
    if config.meshing.clip_region not in CLIP_REGIONS:
        raise ConfigError(f"meshing.clip_region: must be one of {', '.join(CLIP_REGIONS)}, got "
                          f"{config.meshing.clip_region!r}")
    optim = config.optim
    if optim.budget not in BUDGETS:
        raise ConfigError(f"optim.budget: must be one of {', '.join(BUDGETS)}, got {optim.budget!r}")
    if optim.need_min_steps < 1:
        raise ConfigError(f"optim.need_min_steps: must be at least 1, got {optim.need_min_steps}")
    if optim.need_max_steps != 0 and optim.need_max_steps < optim.steps_per_frame:
        raise ConfigError(f"optim.need_max_steps: must be 0 (twice steps_per_frame) or at least steps_per_frame "
                          f"({optim.steps_per_frame}), got {optim.need_max_steps}")
    priors = config.priors
    if priors.mode not in ("auto", "gt"):
        raise ConfigError(f"priors.mode: must be 'auto' or 'gt', got {priors.mode!r}")
    for name in ("top_k", "max_attempts", "attempts_per_frame", "retry_interval_frames"):
        if getattr(priors, name) < 1:
            raise ConfigError(f"priors.{name}: must be at least 1, got {getattr(priors, name)}")
    if priors.retry_pixel_factor <= 1.0:
        raise ConfigError(f"priors.retry_pixel_factor: must exceed 1, got {priors.retry_pixel_factor}")
    if not 0.0 <= priors.synthesis_fraction < 1.0:
        raise ConfigError(f"priors.synthesis_fraction: must be in [0, 1), got {priors.synthesis_fraction}")
    if config.optim.finish_min_steps < 0:
        raise ConfigError(f"optim.finish_min_steps: must be at least 0, got {config.optim.finish_min_steps}")
    if not config.objects.cloud_max_foreign_ratio >= 0:
        raise ConfigError(f"objects.cloud_max_foreign_ratio: must be at least 0 (0 = off), got "
                          f"{config.objects.cloud_max_foreign_ratio}")
    if not config.objects.cloud_min_component_area_m2 >= 0:
        raise ConfigError(f"objects.cloud_min_component_area_m2: must be at least 0, got "
                          f"{config.objects.cloud_min_component_area_m2}")
    fractions = {"objects.pause_loss_range_frac": (config.objects.pause_loss_range_frac, math.inf),
                 "meshing.min_component_area_frac": (config.meshing.min_component_area_frac, 1.0),
                 "objects.cloud_min_component_frac": (config.objects.cloud_min_component_frac, 1.0),
                 "objects.cloud_edge_window_px": (config.objects.cloud_edge_window_px, math.inf),
                 "objects.cloud_edge_gap_px": (config.objects.cloud_edge_gap_px, math.inf),
                 "objects.cloud_min_neighbours": (config.objects.cloud_min_neighbours, 26)}
    registration = priors.registration
    for name in ("min_fitness", "min_in_mask", "min_not_in_front", "ransac_confidence"):
        fractions[f"priors.registration.{name}"] = (getattr(registration, name), 1.0)
    for name, (value, upper) in fractions.items():
        if not 0.0 <= value <= upper:
            raise ConfigError(f"{name}: must be in [0, {upper:g}], got {value}")
    for name in ("ransac_restarts", "ransac_iterations", "icp_iterations", "normal_max_neighbours", "max_neighbours"):
        if getattr(registration, name) < 1:
            raise ConfigError(f"priors.registration.{name}: must be at least 1, got {getattr(registration, name)}")
    if not registration.icp_distances_voxels or min(registration.icp_distances_voxels) <= 0:
        raise ConfigError(f"priors.registration.icp_distances_voxels: must be positive distances, got "
                          f"{list(registration.icp_distances_voxels)}")
