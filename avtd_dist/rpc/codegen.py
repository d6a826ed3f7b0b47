"""Regenerates the committed Python code of protos/avtd/v1/avtd.proto: `python -m avtd_dist.rpc.codegen`.

The generated modules are committed (avtd_dist/rpc/gen/) so that running the service needs only
grpcio and protobuf; grpcio-tools is a dev dependency. tests/rpc/test_codegen.py regenerates into
a temporary directory and checks the committed files are identical.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROTO_ROOT = ROOT / "protos"
PROTO = "avtd/v1/avtd.proto"
GEN_DIR = Path(__file__).resolve().parent / "gen"
FILES = ("avtd_pb2.py", "avtd_pb2.pyi", "avtd_pb2_grpc.py")


def generate(out_dir: Path) -> list[Path]:
    """Runs protoc on protos/ into out_dir and returns the generated files (flat, as committed)."""
    from grpc_tools import protoc

    out_dir = Path(out_dir)
    work = out_dir / "_protoc"
    work.mkdir(parents=True, exist_ok=True)
    args = ["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"--python_out={work}", f"--pyi_out={work}",
            f"--grpc_python_out={work}", str(PROTO_ROOT / PROTO)]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed on {PROTO_ROOT / PROTO}")
    produced = []
    for name in FILES:
        text = (work / "avtd" / "v1" / name).read_text()
        # protoc writes an absolute import of the proto's package (`from avtd.v1 import avtd_pb2`);
        # the modules live inside avtd_dist.rpc.gen, so make it relative.
        text = text.replace("from avtd.v1 import avtd_pb2 as", "from . import avtd_pb2 as")
        (out_dir / name).write_text(text)
        produced.append(out_dir / name)
    for path in sorted(work.rglob("*"), reverse=True):
        path.unlink() if path.is_file() else path.rmdir()
    work.rmdir()
    return produced


def main() -> int:
    for path in generate(GEN_DIR):
        print(path.relative_to(ROOT))
    return 0


if __name__ == "__main__":
    sys.exit(main())
