"""SymNet network (encoder, decoder, CPR pose head) and its losses; see :mod:`symnet.model.net`."""

from symnet.model.net import CPR, SITE_Z_UNIT_MM, SymNet, build_model, load_pretrained_backbone

__all__ = ["SymNet", "CPR", "build_model", "load_pretrained_backbone", "SITE_Z_UNIT_MM"]
