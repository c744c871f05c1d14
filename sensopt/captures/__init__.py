"""Captures: clear and condition frames at P poses, read and validated from .npz archives and
PNG folders, with cropping and area downsampling."""
