"""Plain-torch graph layers."""

from .tag_conv import TAGConv, tag_conv

__all__ = ["TAGConv", "tag_conv"]
