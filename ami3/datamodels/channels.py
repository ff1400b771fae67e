"""Splodge-scale channels of an observables product (see ``observables``)."""

from __future__ import annotations

#: Primary card: 1-based OI_WAVELENGTH channel of the splodge centres (several channels).
CENTRE_CHANNEL_KEY = "AMI3CHAN"


def channel_list(product) -> list:
    """The product's channels in file order: the centre (``product``) and its
    ``side_channels``, by decreasing wavelength (increasing splodge scale)."""
    return sorted([product, *product.side_channels], key=lambda c: -float(c.wavelength))


def centre_index(product) -> int:
    """0-based index of the centre channel in :func:`channel_list`."""
    return next(k for k, c in enumerate(channel_list(product)) if c is product)
