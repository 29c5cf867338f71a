"""The experimenter's app (`make app`): wires the pages. Each page is one file in study/app_pages/
(not pages/, which Streamlit would read as its older multipage layout and run a page without this
script); the long work runs in study/runner.py; what pages share is in study/app_state.py.
docs/app.md describes the session flow."""

import streamlit as st

from tahsc.study.app_state import land_unknown_addresses_on_the_start_page, show_error

st.set_page_config(page_title="TAHSC study", page_icon=":material/precision_manufacturing:", layout="wide")
PAGES = [
    st.Page("app_pages/subjects.py", title="Subjects", icon=":material/group:"),
    st.Page("app_pages/session.py", title="Session", icon=":material/play_circle:", default=True),
    st.Page("app_pages/policies.py", title="Policies", icon=":material/psychology:"),
    st.Page("app_pages/analysis.py", title="Analysis", icon=":material/analytics:"),
    st.Page("app_pages/settings.py", title="Settings", icon=":material/settings:"),
]
land_unknown_addresses_on_the_start_page({p.url_path for p in PAGES})
page = st.navigation(PAGES)
try:
    page.run()
except Exception as e:  # an error no page expected: said plainly, the traceback goes to the log
    show_error(e)
