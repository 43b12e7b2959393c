"""pointuv: Point-UV diffusion (ICCV 2023), its baselines, and the evaluation harness.

Packages:
    pointuv.data       mesh preparation: normalise, UV atlas, shape maps, GT texture, points
    pointuv.ops        PVCNN point/voxel operators in pure PyTorch
    pointuv.diffusion  noise schedules, forward process, posteriors, samplers
    pointuv.models     networks: PVCNN2 coarse net, U-Net fine net
    pointuv.render     cameras, G-buffers, deferred (differentiable) texture rendering
    pointuv.train      generic training loop, EMA, checkpoints, DDP
    pointuv.methods    the method interface, registry and Point-UV itself
    baselines          PVD-Tex, Texture Fields, 2D UV diffusion
    eval               protocol, Inception features, FID / KID / LPIPS, evaluation entry points
"""

__version__ = "0.1.0"
