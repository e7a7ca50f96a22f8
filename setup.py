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
        # pytest-xdist: make test runs the suite on TEST_WORKERS processes (tests/conftest.py groups them)
        "test": ["pytest>=8,<10", "pytest-xdist>=3.5,<4"],
        # rerun's SDK, viewer and .rrd reader (the API moves between minor versions: pinned to one)
        "viewer": ["rerun-sdk>=0.46,<0.47"],
        # Batch work on Ray (tools/run_batch.py, --workers/--ray-address); ray:// addresses need ray[client].
        "batch": ["ray>=2.9,<3"],
    },
    # the same commands as tools/*.py (thin wrappers over these mains)
    entry_points={"console_scripts": [
        "priormap-generate = scenes.cli:main",
        "priormap-reconstruct = engine.cli.reconstruct:main",
        "priormap-evaluate = engine.cli.evaluate:main",
        "priormap-build-library = engine.cli.build_library:main",
        "priormap-benchmark = engine.cli.benchmark:main",
        "priormap-run-batch = engine.benchmarks.batch:main",
    ]},
)
