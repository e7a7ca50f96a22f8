"""MuJoCo model of a composed scene (MjSpec), physics settling, and GT meshes from the compiled model.

Facts this relies on (docs/conventions.md, "MuJoCo"): MjSpec mesh texcoords take v = 0 at the image
top, so OBJ/trimesh UVs go in as (u, 1 - v); walls and floor are planes; MuJoCo recentres meshes
internally, so GT meshes are read back from the compiled model (mesh_vert + geom_xpos/xmat), never
from the inputs. mujoco is imported inside functions: it is optional on the GPU machine.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from scenes.layout import SceneObject
from scenes.spec import SceneSpec


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    fovy_deg: float = 55.0
    """Vertical field of view of the camera, degrees."""
    znear: float = 0.02
    """Near clipping distance, metres (set explicitly: MuJoCo scales it by the model extent)."""
    zfar: float = 30.0
    """Far clipping distance, metres."""
    shadows: bool = True
    """Let the main (ceiling) light cast shadows (~+40 % render time)."""
    floor_tile: float = 2.0
    """Side of one floor texture tile, metres."""
    wall_tile: float = 2.0
    """Side of one wall texture tile, metres."""
    settle_seconds: float = 1.5
    """Simulated time for physics settling, seconds."""


BACKGROUND_GEOM_PREFIX = "room_"


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return quat


def _add_texture(s, name: str, image: np.ndarray) -> None:
    import mujoco

    image = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
    texture = s.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, width=image.shape[1],
                            height=image.shape[0], nchannel=3)
    texture.data = image.tobytes()  # the bytes attribute is ~50x faster than the constructor's int list


def add_lights(s, room_size: tuple[float, float], height: float, shadows: bool) -> None:
    """The scene's two fixed directional lights (z up); the library renderer uses the same ones so
    objects keep the colours they have in the videos."""
    import mujoco

    sx, sy = room_size
    s.worldbody.add_light(name="ceiling", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                          pos=[0.3 * sx, -0.2 * sy, height], dir=[-0.3, 0.25, -1.0], diffuse=[0.5, 0.5, 0.47],
                          specular=[0.1, 0.1, 0.1], ambient=[0.0, 0.0, 0.0], castshadow=shadows)
    # a directional fill light carries the ambient term: spot/point lights scale their ambient by the
    # cone and a shadowing light loses its ambient in shadow (fixed-function OpenGL), both giving black
    s.worldbody.add_light(name="fill", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[-0.3 * sx, 0.3 * sy, height],
                          dir=[0.35, -0.3, -0.8], diffuse=[0.22, 0.21, 0.2], specular=[0.0, 0.0, 0.0],
                          ambient=[0.4, 0.4, 0.42], castshadow=False)


def add_textured_mesh(s, key: int, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                      texture: np.ndarray) -> None:
    """Mesh `mesh_<key>`, texture `tex_<key>` and material `mat_<key>` of one textured object
    (uv: OBJ convention, one per vertex; texture uint8 [H, W, 3])."""
    import mujoco

    uv = np.asarray(uv, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int32)
    texcoord = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)
    s.add_mesh(name=f"mesh_{key}", uservert=np.asarray(vertices, dtype=np.float64).ravel().tolist(),
               userface=faces.ravel().tolist(), usertexcoord=texcoord.ravel().tolist(),
               userfacetexcoord=faces.ravel().tolist(), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    _add_texture(s, f"tex_{key}", texture)
    material = s.add_material(name=f"mat_{key}", specular=0.15, shininess=0.3, reflectance=0.0)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"tex_{key}"


def room_planes(spec: SceneSpec) -> list[tuple[str, str, np.ndarray, np.ndarray, tuple[float, float]]]:
    """(name, class, centre, rotation whose z is the inward normal, half sizes) for floor and walls."""
    sx, sy = spec.room.size
    h = spec.room.wall_height
    planes = [("room_floor", "floor", np.zeros(3), np.eye(3), (sx / 2, sy / 2))]
    up = np.array([0.0, 0.0, 1.0])
    for name, centre, normal, half_width in (
            ("room_wall_xp", (sx / 2, 0, h / 2), (-1, 0, 0), sy / 2),
            ("room_wall_xn", (-sx / 2, 0, h / 2), (1, 0, 0), sy / 2),
            ("room_wall_yp", (0, sy / 2, h / 2), (0, -1, 0), sx / 2),
            ("room_wall_yn", (0, -sy / 2, h / 2), (0, 1, 0), sx / 2)):
        z = np.array(normal, dtype=float)
        x = np.cross(up, z)
        planes.append((name, "wall", np.array(centre, dtype=float), np.stack([x, up, z], axis=1), (half_width, h / 2)))
    return planes


def build_model(spec: SceneSpec, objects: list[SceneObject], room_textures: dict[str, np.ndarray],
                config: ModelConfig, width: int, height: int, free: set[str] = frozenset()):
    """Compile the scene; bodies named in `free` get a free joint and collide (for settling)."""
    import mujoco

    s = mujoco.MjSpec()
    s.modelname = spec.name
    s.compiler.degree = False
    s.visual.headlight.active = 0
    s.visual.global_.offwidth = max(width, 64)
    s.visual.global_.offheight = max(height, 64)
    s.visual.quality.offsamples = 0  # multisampling would blend segmentation id colours at edges
    s.visual.quality.shadowsize = 1024
    extent = float(np.linalg.norm([*spec.room.size, spec.room.wall_height]))
    s.stat.extent = extent
    s.stat.center = [0.0, 0.0, spec.room.wall_height / 2]
    s.visual.map.znear = config.znear / extent
    s.visual.map.zfar = config.zfar / extent
    s.option.timestep = 0.002

    for key, tile in (("floor", config.floor_tile), ("wall", config.wall_tile)):
        image = room_textures[key]
        _add_texture(s, f"tex_{key}", image)
        material = s.add_material(name=f"mat_{key}", texuniform=True, texrepeat=[1.0 / tile, 1.0 / tile],
                                  specular=0.1, shininess=0.2, reflectance=0.0)
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"tex_{key}"
    for name, cls, centre, R, half in room_planes(spec):
        s.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half[0], half[1], 0.05],
                             pos=centre, quat=_quat_from_matrix(R), material=f"mat_{cls}",
                             contype=1 if cls == "floor" else 0, conaffinity=1 if cls == "floor" else 0,
                             castshadow=False)  # no ceiling: walls would shade the room like a courtyard

    add_lights(s, spec.room.size, spec.room.wall_height, config.shadows)
    s.worldbody.add_camera(name="render", fovy=config.fovy_deg)

    for obj in objects:
        asset = obj.asset
        add_textured_mesh(s, obj.instance_id, asset.mesh.vertices, asset.mesh.faces, asset.uv, asset.texture)
        T = obj.T_world_object
        body = s.worldbody.add_body(name=f"obj_{obj.instance_id}", pos=T[:3, 3], quat=_quat_from_matrix(T[:3, :3]))
        collide = obj.name in free
        if collide:
            body.add_freejoint()
        body.add_geom(name=f"geom_{obj.instance_id}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"mesh_{obj.instance_id}",
                      material=f"mat_{obj.instance_id}", contype=1, conaffinity=1, density=500.0,
                      friction=[1.0, 0.01, 0.001])
    try:
        return s.compile()
    except ValueError as error:
        raise RuntimeError(f"{spec.source}: MuJoCo could not compile the scene: {error}") from None


def body_poses(model, data, objects: list[SceneObject]) -> dict[int, np.ndarray]:
    import mujoco

    poses = {}
    for obj in objects:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obj_{obj.instance_id}")
        T = np.eye(4)
        T[:3, :3] = data.xmat[body].reshape(3, 3)
        T[:3, 3] = data.xpos[body]
        poses[obj.instance_id] = T
    return poses


def settle(spec: SceneSpec, objects: list[SceneObject], room_textures: dict[str, np.ndarray], config: ModelConfig,
           movable: set[str]) -> list[SceneObject]:
    """Let the objects named in `movable` fall and come to rest under gravity; others stay fixed."""
    import mujoco

    lifted = []
    for obj in objects:
        T = obj.T_world_object.copy()
        if obj.name in movable:
            T[2, 3] += 0.002  # start just above the support so contacts begin unloaded
        lifted.append(dataclasses.replace(obj, T_world_object=T))
    model = build_model(spec, lifted, room_textures, config, 64, 64, free=set(movable))
    data = mujoco.MjData(model)
    steps = int(round(config.settle_seconds / model.opt.timestep))
    for step in range(steps):
        mujoco.mj_step(model, data)
        if step > 100 and np.abs(data.qvel).max(initial=0.0) < 1e-3:
            break
    mujoco.mj_forward(model, data)
    poses = body_poses(model, data, objects)
    return [dataclasses.replace(obj, T_world_object=poses[obj.instance_id]) for obj in objects]


def object_geom_ids(model, objects: list[SceneObject]) -> dict[int, int]:
    """instance id -> geom id, found through the body tree (the geom of body obj_<id>)."""
    import mujoco

    result = {}
    for obj in objects:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obj_{obj.instance_id}")
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
        if len(geoms) != 1:
            raise RuntimeError(f"body obj_{obj.instance_id} has {len(geoms)} geoms, expected 1")
        result[obj.instance_id] = geoms[0]
    return result


def gt_object_meshes(model, data, objects: list[SceneObject]) -> dict[int, trimesh.Trimesh]:
    """World-frame meshes exactly as MuJoCo renders them."""
    meshes = {}
    for instance_id, geom in object_geom_ids(model, objects).items():
        mesh_id = model.geom_dataid[geom]
        v0, nv = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        f0, nf = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        local = model.mesh_vert[v0:v0 + nv].astype(np.float64)
        world = local @ data.geom_xmat[geom].reshape(3, 3).T + data.geom_xpos[geom]
        meshes[instance_id] = trimesh.Trimesh(world, model.mesh_face[f0:f0 + nf].copy(), process=False)
    return meshes


def gt_room_meshes(model, data) -> dict[str, trimesh.Trimesh]:
    """Floor and wall planes as two-triangle quads in the world frame, keyed by 'floor'/'wall'."""
    import mujoco

    parts: dict[str, list[trimesh.Trimesh]] = {"floor": [], "wall": []}
    for geom in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or ""
        if not name.startswith(BACKGROUND_GEOM_PREFIX):
            continue
        sx, sy = model.geom_size[geom][:2]
        local = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], dtype=np.float64)
        world = local @ data.geom_xmat[geom].reshape(3, 3).T + data.geom_xpos[geom]
        parts["floor" if name == "room_floor" else "wall"].append(
            trimesh.Trimesh(world, np.array([[0, 1, 2], [0, 2, 3]]), process=False))
    return {key: trimesh.util.concatenate(value) for key, value in parts.items()}


def background_geom_classes(model) -> dict[int, str]:
    import mujoco

    result = {}
    for geom in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or ""
        if name.startswith(BACKGROUND_GEOM_PREFIX):
            result[geom] = "floor" if name == "room_floor" else "wall"
    return result
