"""Slot layout of a collapsed lobe set, shared by the builder and the kernels.

A lobe set has two faces (front: the viewer on the side the face normal points
to; back: the other side, evaluated with normals flipped). Each face has ten
slots, sharpest first within a type::

    0 diffuse            5 transmitted diffuse
    1 specular 0         6 transmitted specular 0
    2 specular 1         7 transmitted specular 1
    3 reflection 0       8 refraction 0
    4 reflection 1       9 refraction 1

so a collapsed stack holds at most 1 diffuse, 2 specular and 2 reflection lobes
per side, whatever the number of layers. A single layer uses slots 0, 1, 3, 5,
6 and 8. Lobe ids returned by ``sample_bsdf`` are ``10·face + slot``.

Each active slot owns ``FIELDS_PER_SLOT`` rows of the field array:
C⊥ (rgb), C∥ (rgb), p_t, p_b, η, table coordinate. Frames (normal, tangent)
are 6 rows each, shared by the slots that use them; rows 0–2 are the face normal.
"""

SLOTS_PER_FACE = 10
N_SLOTS = 2 * SLOTS_PER_FACE
FIELDS_PER_SLOT = 10
FRAME_ROWS = 6
FACE_ROWS = 3

KIND_DIFFUSE = 0
KIND_HIGHLIGHT = 1
KIND_TRANSMITTED_DIFFUSE = 2
KIND_TRANSMITTED_HIGHLIGHT = 3

#: Lobe kind of each slot of a face.
SLOT_KIND = (0, 1, 1, 1, 1, 2, 3, 3, 3, 3)

DIFFUSE = 0
SPECULAR = (1, 2)
REFLECTION = (3, 4)
TRANSMITTED_DIFFUSE = 5
TRANSMITTED_SPECULAR = (6, 7)
REFRACTION = (8, 9)

SLOT_NAMES = (
    "diffuse", "specular0", "specular1", "reflection0", "reflection1",
    "transmitted_diffuse", "transmitted_specular0", "transmitted_specular1",
    "refraction0", "refraction1",
)
#: Name of every lobe id (``10·face + slot``).
LOBE_NAMES = tuple(f"{face}.{name}" for face in ("front", "back") for name in SLOT_NAMES)

#: Field offsets inside a slot.
F_CPERP = 0
F_CPAR = 3
F_P_T = 6
F_P_B = 7
F_ETA = 8
F_TABLE = 9
