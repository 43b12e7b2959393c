"""The metric library: protocol, renders, Inception features, FID / KID / LPIPS, bootstrap, schema.

It imports only `pointuv`; the application that drives it (bench, reports, gate) is `harness`.
"""
