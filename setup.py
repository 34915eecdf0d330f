"""ament_python package: installs mambatrack_ros and msg_adapters, the ROS way and the pip way.

The CPU selective-scan kernel (mambatrack_ros/model/csrc/selective_scan.cpp) is compiled here, at install,
by torch's BuildExtension, so `pip install`, `pip install -e .` and colcon's `setup.py build/install/develop`
all ship it and nothing is compiled at run time. That makes torch (the one the package will run with) and a
C++17 compiler build requirements: pip needs `--no-build-isolation` (an isolated build env has no torch, or
another one whose ABI the kernel would not match); colcon runs setup.py in the environment itself.
"""
import platform
from glob import glob

from setuptools import find_packages, setup

try:
    from torch.utils.cpp_extension import BuildExtension, CppExtension
except ImportError as err:  # pip's default isolated build env, or torch not installed yet
    raise SystemExit(
        f"mambatrack_ros builds its scan kernel against the installed torch, which does not import here ({err}). "
        "Install torch first, then `pip install --no-build-isolation .` (or -e .); colcon builds need torch in "
        "the environment colcon runs in.") from None

PACKAGE = "mambatrack_ros"
KERNEL_SOURCE = f"{PACKAGE}/model/csrc/selective_scan.cpp"
KERNEL_FLAGS = ["-O3", "-fno-math-errno", "-fopenmp"]  # at::parallel_for is OpenMP pragmas in torch's headers


def scan_kernels() -> list:
    """The portable kernel everywhere, plus an AVX2+FMA one on x86-64; selective_scan.py loads the one the
    CPU can run, so a package built on one x86 machine still runs on another without AVX2.
    """
    variants = {"_scan_generic": []}
    if platform.machine().lower() in ("x86_64", "amd64"):
        variants["_scan_avx2"] = ["-mavx2", "-mfma"]
    return [CppExtension(f"{PACKAGE}.model.{name}", [KERNEL_SOURCE], extra_compile_args=KERNEL_FLAGS + extra,
                         extra_link_args=["-fopenmp"]) for name, extra in variants.items()]


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["mambatrack_ros", "mambatrack_ros.*", "msg_adapters", "msg_adapters.*"]),
    package_data={PACKAGE: ["weights/*.pt", "weights/*.md"]},
    ext_modules=scan_kernels(),
    cmdclass={"build_ext": BuildExtension},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml") + glob("params/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools", "numpy", "opencv-python-headless", "rosbags", "torch"],
    extras_require={"tokenizer": ["tokenizers"], "test": ["pytest"], "nanotrack3": ["onnxruntime", "onnx", "pyyaml"]},
    zip_safe=False,
    maintainer="mambatrack_ros developers",
    maintainer_email="mambatrack-ros@example.invalid",
    description="MambaTrack night UAV single-object tracker as a ROS 2 Jazzy node",
    license="Apache-2.0",
    # Tracking commands set the OpenMP environment before they import torch (mambatrack_ros.entry; the node's
    # main does it itself); training keeps the environment it is given.
    entry_points={
        "console_scripts": [
            "mambatrack_node = mambatrack_ros.node.__main__:main",
            "mambatrack_lifecycle_node = mambatrack_ros.node.__main__:lifecycle_main",
            "mambatrack-info = mambatrack_ros.entry:info",
            "mambatrack-replay = mambatrack_ros.entry:replay",
            "mambatrack-play = mambatrack_ros.bag.play:main",
            "mambatrack-record = mambatrack_ros.bag.record:main",
            "mambatrack-convert = mambatrack_ros.bag.convert:main",
            "mambatrack-demo = mambatrack_ros.entry:demo",
            "mambatrack-eval = mambatrack_ros.entry:evaluate",
            "mambatrack-train = mambatrack_ros.training.cli:main",
        ],
    },
)
