"""XDMF (version 3) beside a run file, so ParaView opens the particles as a time series.

Each frame is a Polyvertex grid whose arrays are hyperslabs of the concatenated
``/particles/*`` datasets. Open the ``.xdmf`` file in ParaView with the "Xdmf3 Reader" and use
a Point Gaussian representation (radius array: ``radius``) to see spheres.
"""

from __future__ import annotations

import os
from xml.sax.saxutils import quoteattr

import h5py

ATTRIBUTES = {
    # field: (XDMF AttributeType, components)
    "velocity": ("Vector", 3),
    "angular_velocity": ("Vector", 3),
    "orientation": ("Matrix", 4),
    "radius": ("Scalar", 1),
    "id": ("Scalar", 1),
    "template": ("Scalar", 1),
    "material": ("Scalar", 1),
}

_NUMBER_TYPES = {"f": "Float", "i": "Int", "u": "UInt"}


def _slab(h5name: str, dataset: h5py.Dataset, start: int, count: int) -> str:
    components = dataset.shape[1:] or ()
    dims_full = " ".join(str(d) for d in dataset.shape)
    width = components[0] if components else 1
    kind = _NUMBER_TYPES[dataset.dtype.kind]
    precision = dataset.dtype.itemsize
    if components:
        select = f"{start} 0 1 1 {count} {width}"
        dims = f"{count} {width}"
    else:
        select = f"{start} 1 {count}"
        dims = f"{count}"
    return (f'<DataItem ItemType="HyperSlab" Dimensions="{dims}" Type="HyperSlab">'
            f'<DataItem Dimensions="{3 if not components else "3 2"}" Format="XML">{select}</DataItem>'
            f'<DataItem Dimensions="{dims_full}" NumberType="{kind}" Precision="{precision}" Format="HDF">'
            f'{h5name}:{dataset.name}</DataItem></DataItem>')


def write_xdmf(h5_path, xdmf_path=None) -> str:
    """Write the XDMF index of a run file (default: same name, ``.xdmf``). Returns its path."""
    h5_path = os.fspath(h5_path)
    if xdmf_path is None:
        xdmf_path = os.path.splitext(h5_path)[0] + ".xdmf"
    from .hdf5 import RunFile

    with RunFile(h5_path) as run:
        f = run.file
        frames = run.frame_count
        times = f["frames"]["time"][:frames]
        offsets = f["frames"]["particle_offset"][:frames]
        counts = f["frames"]["particle_count"][:frames]
        particles = f["particles"]
        h5name = os.path.basename(h5_path)
        lines = ['<?xml version="1.0" ?>', '<Xdmf Version="3.0">', "<Domain>",
                 '<Grid Name="particles" GridType="Collection" CollectionType="Temporal">']
        for k in range(frames):
            start, count = int(offsets[k]), int(counts[k])
            lines.append(f'<Grid Name={quoteattr(f"frame_{k}")} GridType="Uniform">')
            lines.append(f'<Time Value="{float(times[k])!r}"/>')
            lines.append(f'<Topology TopologyType="Polyvertex" NumberOfElements="{count}" NodesPerElement="1"/>')
            lines.append('<Geometry GeometryType="XYZ">' + _slab(h5name, particles["position"], start, count)
                         + "</Geometry>")
            for name, (kind, _) in ATTRIBUTES.items():
                if name in particles:
                    lines.append(f'<Attribute Name="{name}" AttributeType="{kind}" Center="Node">'
                                 + _slab(h5name, particles[name], start, count) + "</Attribute>")
            lines.append("</Grid>")
        lines += ["</Grid>", "</Domain>", "</Xdmf>", ""]
    tmp = xdmf_path + ".tmp"
    with open(tmp, "w") as out:
        out.write("\n".join(lines))
    os.replace(tmp, xdmf_path)
    return xdmf_path
