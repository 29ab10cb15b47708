"""What the 3D view draws, as data and with no Qt: the layers' pyvista meshes in {B} (or in a
frame the view then places) and the point sets it shows. `gui.viewport` puts them on screen."""
