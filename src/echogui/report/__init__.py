"""The examination report: a PDF a cardiologist can read and file, made from a session folder
(`echogui session report`, File -> Export report). Above workflow and drawing: it takes the
texts from workflow.report and the plots and meshes from drawing; no Qt.

    content.collect   session folder -> ReportContent (identifiers, calibration, coverage, pose, timings)
    snapshot          the 3D view rendered off-screen
    pdf.write_report  session folder -> REPORT.pdf (matplotlib's PDF backend)
"""
