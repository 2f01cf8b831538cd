"""The vector instruction set ATen picked on this machine, read once: it decides both the width of the vectors
torchhand's compiled hot path is built with (``optim.icp_pso._OPTIONS``) and which integer key the
nearest-sphere table ranks spheres by (``cost.nearest_sphere_t``), and the two must agree."""
import torch

#: ATen's kernels and inductor's default C++ code are 512-bit here (``ATEN_CPU_CAPABILITY`` can lower it).
AVX512 = torch.backends.cpu.get_cpu_capability() == "AVX512"
