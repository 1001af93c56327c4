"""The NVDB API Les V4 object model the parser reads and the test-data builder writes.

Object types 95 Skiltpunkt (the sign point) and 96 Skiltplate (the plate) come from `geoloc.vocab`; here are
their names, the property ids read (5530 Skiltnummer, 1910 Tekst, 1894 Ansiktsside, the point geometry 4794 /
4795), the relation from point to plates (220004), the srid asked for by default (5973: ETRS89 / UTM 33N +
NN2000 height) and NVDB's "height unknown" value. See `../shared/notes/nvdb.md` for the API itself.
"""

from __future__ import annotations

from geoloc.vocab import TYPE_SKILTPLATE, TYPE_SKILTPUNKT

DEFAULT_SRID = 5973
TYPE_NAMES = {TYPE_SKILTPUNKT: "Skiltpunkt", TYPE_SKILTPLATE: "Skiltplate"}
REL_SKILTPLATE = 220004  # Skiltpunkt -> Skiltplate, "Assosierte Skiltplate" (KOMPOSISJON)
REL_SKILTPLATE_ASSOC = 200004  # the association inside that list
PROP_SKILTNUMMER = 5530
PROP_TEKST = 1910
PROP_ANSIKTSSIDE = 1894
PROP_GEOM = {TYPE_SKILTPUNKT: 4794, TYPE_SKILTPLATE: 4795}  # "Geometri, punkt"
UNKNOWN_HEIGHT = -999999.0
