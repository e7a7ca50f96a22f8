"""priormap: online object-level neural RGB-D reconstruction with reusable object priors."""
from setuptools import find_packages, setup

setup(
    name="priormap",
    version="0.1.0",
    description="Online object-level neural implicit mapping from RGB-D video with object libraries",
    python_requires=">=3.11,<3.13",
    packages=find_packages(include=["engine*", "kernels*", "scenes*"]),
    package_data={"scenes": ["presets/*.json"]},
    install_requires=[
        "numpy>=1.26,<3",
        "taichi==1.7.4",
        "warp-lang>=1.9,<2",
        "open3d>=0.18,<0.21",
        "trimesh>=4.0,<6",
        "mujoco>=3.2,<5",
        "imageio>=2.31,<3",
        "pillow>=10",
        "scipy>=1.11,<2",
        "rich>=13",
        "tqdm>=4.66",
        "matplotlib>=3.8,<4",
    ],
    extras_require={
        "test": ["pytest>=8,<10"],
        # Batch work on Ray (tools/run_batch.py, --workers/--ray-address); ray:// addresses need ray[client].
        "batch": ["ray>=2.9,<3"],
    },
)
