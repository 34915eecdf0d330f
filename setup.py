"""ament_python package: installs mambatrack_ros and msg_adapters, the ROS way and the pip way."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "mambatrack_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["mambatrack_ros", "mambatrack_ros.*", "msg_adapters", "msg_adapters.*"]),
    package_data={PACKAGE: ["weights/*.pt", "weights/*.md", "model/csrc/*.cpp"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml") + glob("params/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools", "numpy", "opencv-python-headless", "rosbags", "torch"],
    extras_require={"tokenizer": ["tokenizers"], "test": ["pytest"]},
    zip_safe=False,
    maintainer="mambatrack_ros developers",
    maintainer_email="mambatrack-ros@example.invalid",
    description="MambaTrack night UAV single-object tracker as a ROS 2 Jazzy node",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mambatrack_node = mambatrack_ros.node.__main__:main",
            "mambatrack_lifecycle_node = mambatrack_ros.node.__main__:lifecycle_main",
            "mambatrack-info = mambatrack_ros.model.info:main",
            "mambatrack-replay = mambatrack_ros.bag.replay:main",
            "mambatrack-play = mambatrack_ros.bag.play:main",
            "mambatrack-record = mambatrack_ros.bag.record:main",
            "mambatrack-convert = mambatrack_ros.bag.convert:main",
            "mambatrack-demo = mambatrack_ros.bag.demo:main",
            "mambatrack-eval = mambatrack_ros.evaluation.cli:main",
            "mambatrack-train = mambatrack_ros.training.cli:main",
        ],
    },
)
