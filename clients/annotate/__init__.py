"""The web annotation form (`keyloc annotate`): a small HTTP server and one page that talk to the scene server.

- view.py: the orbit camera (OpenCV convention, T_cam_model = (R, t));
- session.py: the mesh, the view, the keypoint list with undo, and the scene ops behind each page action;
- paths.py: confinement of page-given file paths to the start folder;
- server.py: the HTTP server (routes, body-size limit, content-type and Host checks);
- static/: index.html, app.js, style.css.
"""
