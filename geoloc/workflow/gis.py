"""GIS publishing: with a PostGIS store shared by a team, the session's NVDB matches go to the
`gis_nvdb_matches` table (QGIS reads it), from a background thread once changes settle."""


from __future__ import annotations

from geoloc.workflow.workers import _Publisher


class GisPublishing:
    """`SessionWorkflow`'s GIS publishing (a mixin: the state is `SessionWorkflow`'s)."""

    def _start_publisher(self) -> None:
        """Publish after each change when the store is a shared PostgreSQL store with PostGIS and there is NVDB."""
        self._publisher: _Publisher | None = None
        if getattr(self.session, "shared", False) and not self.session.readonly and not self.session.gis_problem \
                and self.nvdb_data.available:
            self._publisher = _Publisher(self._publish_matches)
            self._publisher.queue(None)

    def _publish_matches(self, _ids=None) -> None:
        with self.lock:
            m = self.nvdb_matches().copy()
        self.session.publish_nvdb_matches(m)
