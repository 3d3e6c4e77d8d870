"""Pictures of results: the paper's Fig. 12 picking overlay (:mod:`pomona.visualize.overlay`).

Drawing only: nothing here decides anything about an apple, it draws what
:func:`pomona.localize.localize` decided. Sits beside :mod:`pomona.localize` in the layer order
(imports data, localize and utils; the pipeline's overlay sink and the applications import it).
"""

from pomona.visualize.overlay import NOT_PICKABLE_BGR, PICKABLE_BGR, draw_overlay, write_overlay

__all__ = ["draw_overlay", "write_overlay", "PICKABLE_BGR", "NOT_PICKABLE_BGR"]
