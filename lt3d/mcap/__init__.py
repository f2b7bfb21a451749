"""MCAP recordings: ``lt3d ingest mcap`` (reading) and ``lt3d export mcap`` (writing).

Modules: :mod:`~lt3d.mcap.mapping` (the mapping file and its auto-detected defaults),
:mod:`~lt3d.mcap.decode` (schemas and decoders: Foxglove protobuf and JSON, ROS 2 CDR, ROS 1),
:mod:`~lt3d.mcap.tf` (the transform tree, interpolated lookups), :mod:`~lt3d.mcap.points`
(point clouds of any field layout), :mod:`~lt3d.mcap.boxes` (3D boxes),
:mod:`~lt3d.mcap.inspect` (``lt3d mcap inspect``), :mod:`~lt3d.mcap.ingest` (the ingestion),
:mod:`~lt3d.mcap.export` (the export). Importing the package loads none of them.
"""
