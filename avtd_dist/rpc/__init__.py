"""The avtd.v1 gRPC API: external environments, status and control (protos/avtd/v1/avtd.proto)."""
