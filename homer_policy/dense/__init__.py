"""HoMeR's dense policy: Diffusion Policy on RGB images (ResNet-18 encoders, a FiLM-conditioned 1D
UNet, DDPM training and DDIM sampling).
"""
