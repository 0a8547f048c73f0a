"""ros2_projfusion: an ament_python package that `colcon build` and `pip install` both accept."""
from glob import glob

from setuptools import find_packages, setup

package_name = "ros2_projfusion"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["projfusion_core", "projfusion_core.*",
                                    "ros2_projfusion", "ros2_projfusion.*"]),
    package_data={"projfusion_core": ["weights/*.pt", "weights/*.pt.sha256", "weights/*.json",
                                      "weights/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml", "LICENSE"]),
        ("share/" + package_name + "/config", sorted(glob("config/*.yaml"))),
        ("share/" + package_name + "/launch", sorted(glob("launch/*.launch.py"))),
    ],
    python_requires=">=3.10",
    # torch: satisfied by the CPU build scripts/setup_env.sh installs first (torch==2.13.0
    # from the local index); installed alone, a plain torch requirement would pull a CUDA build
    install_requires=["numpy", "pyyaml", "opencv-python-headless", "rosbags", "mcap",
                      "mcap-ros2-support", "torch>=2.4",
                      # scan-to-scan registration for the ego-motion (projfusion_core.motion)
                      "small_gicp>=1.0"],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        "test": ["pytest", "pytest-xdist", "colcon-core", "colcon-ros", "colcon-python-setup-py",
                 "colcon-package-selection", "ros-jazzy-ament-package",
                 # the lint test: ament_flake8 and the flake8 plugins it runs
                 # (pinned: another plugin version finds other things)
                 "ros-jazzy-ament-flake8==0.17.3", "flake8==7.5.0", "flake8-blind-except==0.2.1",
                 "flake8-builtins==3.2.0", "flake8-class-newline==1.6.0",
                 "flake8-comprehensions==3.17.0", "flake8-deprecated==2.4.0",
                 "flake8-docstrings==1.7.0", "pydocstyle==6.3.0", "flake8-import-order==0.19.2",
                 "flake8-quotes==3.4.0"],
        "lzf": ["lzf"],
    },
    zip_safe=True,
    maintainer="ros2_projfusion developers",
    maintainer_email="maintainers@ros2-projfusion.org",
    description="Online camera-LiDAR extrinsic recalibration (ProjFusion) for ROS 2 Jazzy.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "calibration_node = ros2_projfusion.calibration_node:main",
            "replay = ros2_projfusion.replay.cli:main",
            "projfusion-replay = ros2_projfusion.replay.cli:main",
            "make_bag = ros2_projfusion.make_bag:main",
            "projfusion-make-bag = ros2_projfusion.make_bag:main",
            "projfusion-play = ros2_projfusion.play:main",
            "projfusion-train = projfusion_core.train:main",
            "projfusion-eval = projfusion_core.evaluate:main",
            "projfusion-bench = ros2_projfusion.bench.cli:main",
            "projfusion-import-reference = projfusion_core.checkpoint:import_reference_main",
        ],
    },
)
