"""Campaigns: many runs over one area processed as Dask tasks and adjusted together
(``kls-fusion campaign``; :mod:`kls_fusion.campaign.spec`, :mod:`kls_fusion.campaign.adjustment`)."""
