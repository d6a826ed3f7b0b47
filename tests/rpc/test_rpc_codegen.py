"""The committed generated code is exactly what protoc makes of protos/avtd/v1/avtd.proto."""

from __future__ import annotations

from avtd_dist.rpc import codegen


def test_regenerating_from_protos_gives_the_committed_files(tmp_path):
    produced = codegen.generate(tmp_path)
    assert sorted(p.name for p in produced) == sorted(codegen.FILES)
    for path in produced:
        committed = (codegen.GEN_DIR / path.name).read_text()
        assert path.read_text() == committed, (
            f"avtd_dist/rpc/gen/{path.name} is stale: run `python -m avtd_dist.rpc.codegen` after editing the proto")


def test_generated_service_has_every_rpc():
    from avtd_dist.rpc.gen import avtd_pb2 as pb

    methods = {m.name for m in pb.DESCRIPTOR.services_by_name["Avtd"].methods}
    assert methods == {"GetSpec", "BeginEpisode", "Act", "SendTransitions", "Status", "Checkpoint", "Stop"}
    send = pb.DESCRIPTOR.services_by_name["Avtd"].methods_by_name["SendTransitions"]
    assert send.client_streaming and send.server_streaming


def test_every_rpc_is_registered_with_lenient_parsing():
    from avtd_dist.rpc.gen import avtd_pb2 as pb
    from avtd_dist.rpc.servicer import UNARY

    service = pb.DESCRIPTOR.services_by_name["Avtd"]
    assert set(UNARY) | {"SendTransitions"} == {m.name for m in service.methods}
    for name, (req, resp) in UNARY.items():
        method = service.methods_by_name[name]
        assert (method.input_type, method.output_type) == (req.DESCRIPTOR, resp.DESCRIPTOR)
