"""Generated protobuf code: do not edit. `python -m services.common.protogen` writes it from proto/."""
