"""Generated from protos/avtd/v1/avtd.proto by `python -m avtd_dist.rpc.codegen`; do not edit."""
