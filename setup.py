from setuptools import find_packages, setup

setup(
    name="sb3_spaars",
    version="0.1.0",
    description="SPAARS: safe offline-to-online RL through latent action spaces, for Stable-Baselines3",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    packages=find_packages(include=["sb3_spaars", "sb3_spaars.*"]),
    # The behaviour policies that generate the locomotion datasets, with their provenance files.
    package_data={"sb3_spaars.data": ["behavior_policies/*.zip", "behavior_policies/*.json"]},
    python_requires=">=3.10",
    install_requires=[
        "stable-baselines3>=2.4,<3",
        "sb3-contrib>=2.4,<3",
        # Open range: a CPU build (2.13.0) and any newer CUDA build both satisfy it.
        "torch>=2.3",
        "gymnasium>=1.0,<2",
        "gymnasium-robotics>=1.3,<2",
        # mujoco 4.x breaks FrankaKitchen-v1 (enum comparison in get_joint_qpos); 3.3.x works.
        "mujoco>=3.1,<3.4",
        "minari>=0.5,<0.6",
        "rl-zoo3>=2.4,<3",
        "h5py>=3.8",
        "requests>=2.28",
        "numpy>=1.24",
        "tqdm>=4.60",
        "rich>=10",  # SB3's progress bar (train.py shows it by default)
        "pyyaml>=6",
        "optuna>=3",
        "pandas>=2",  # rl-zoo3 -optimize writes its trial report through optuna's dataframe
        # enjoy.py --record (SB3's VecVideoRecorder writes mp4 through moviepy) and sb3_spaars.plot
        "moviepy>=1.0",
        "matplotlib>=3.5",
        "tensorboard>=2.9",  # --tensorboard-log
    ],
    # ruff and mypy pinned: a new release's rules or formatting must not fail CI on unchanged code.
    extras_require={"test": ["pytest>=7", "ruff==0.17.7", "mypy==2.4.1"]},
)
