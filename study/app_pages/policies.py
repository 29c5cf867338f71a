"""Policies: every policy of the study with its subject, lineage, checksum, training episodes and
test results; mark policy-zero; compare two; export and import policy files."""

import streamlit as st

from tahsc.study.app_data import compare_policies, policies_overview, policy_label
from tahsc.study.app_state import flash, frame, pin_field, pin_ok
from tahsc.study.services import export_policy_bytes, import_policy_bytes

f = frame()
ctx, store, study = f.ctx, f.store, f.study
st.title("Policies")

policies = store.list_policies(study=study)
by_id = {p["id"]: p for p in policies}
zero = store.policy_zero(study)
if zero is None:
    st.info(
        "No policy-zero yet: Subject 0 trains it (their policy is marked when their training "
        "stage ends), or mark an imported one below."
    )

if not policies:
    st.info(
        "No policy in this study yet: policies are stored when a subject's training stage "
        "ends. You can import one below."
    )
else:
    table = policies_overview(store, study)
    st.dataframe(
        table.drop(columns=["policy_id"]),
        hide_index=True,
        column_config={
            "policy_zero": st.column_config.CheckboxColumn("policy-zero"),
            "sha256": st.column_config.TextColumn("sha256", width="small"),
            "test_time_per_epoch_s": st.column_config.NumberColumn("test time / epoch (s)", format="%.2f"),
            "test_success_rate": st.column_config.NumberColumn("test success", format="percent"),
            "test_mean_force_n": st.column_config.NumberColumn("test force (N)", format="%.3f"),
        },
    )
    st.caption(
        "Test results: the test epochs (pre/post blocks) run with the policy, over every "
        "subject tested with it. Training episodes: the episodes whose transitions trained "
        "it. Lineage: the policies it was trained from."
    )

    ids = [p["id"] for p in policies]
    label = lambda pid: policy_label(by_id[pid])  # noqa: E731

    # ---- details, checksum, policy-zero ---------------------------------------------------------
    with st.container(border=True):
        st.subheader("One policy")
        pid = st.selectbox(
            "Policy", ids, format_func=label, key="policy-pick", index=ids.index(zero) if zero in ids else 0
        )
        p = by_id[pid]
        st.markdown(f"**{label(pid)}** · id `{pid}` · sha256 `{p['sha256']}`")
        lineage = store.policy_lineage(pid)
        st.caption("Lineage: " + " ← ".join(policy_label(x) for x in lineage))
        c = st.columns(3)
        if c[0].button("Verify the checksum", key="verify"):
            try:
                store.load_policy_bytes(pid)
            except Exception as e:
                st.error(str(e))
            else:
                st.success(f"The file matches its sha256 ({p['sha256'][:16]}…).")
        try:
            name, data = export_policy_bytes(store, pid)
        except Exception as e:
            c[1].error(f"Cannot export: {e}")
        else:
            c[1].download_button(
                "Export the policy file", data, file_name=name, mime="application/zip", key="export-policy"
            )
        with st.expander("Hyperparameters and metadata"):
            st.json(
                {
                    "hyperparameters": p["hyperparameters"],
                    "meta": p["meta"],
                    "code_version": p["code_version"],
                    "trained_on_episode_ids": p["trained_on_episode_ids"],
                    "imported_from": p["imported_from"],
                },
                expanded=False,
            )

        if pid == zero:
            st.success("This policy is the study's policy-zero.")
        else:
            overwrite = zero is not None
            if overwrite:
                st.warning(
                    f"The study's policy-zero is {label(zero)}. Marking this one replaces "
                    "it for every session that starts from now on: the PIN is needed."
                )
            pin = pin_field("policy-zero") if overwrite else ""
            if st.button("Mark as policy-zero", key="mark-zero", type="primary"):
                if not overwrite or pin_ok(ctx, pin):
                    try:
                        store.mark_policy_zero(pid)
                    except Exception as e:
                        st.error(str(e))
                    else:
                        flash(f"{label(pid)} is now the policy-zero of study {study!r}.")
                        st.rerun()

    # ---- compare -----------------------------------------------------------------------------
    if len(ids) >= 2:
        with st.container(border=True):
            st.subheader("Compare two policies")
            pair = st.columns(2)
            a = pair[0].selectbox("Policy A", ids, format_func=label, key="cmp-a")
            b = pair[1].selectbox("Policy B", ids, format_func=label, key="cmp-b", index=1)
            if a == b:
                st.caption("Pick two different policies.")
            else:
                tests, diffs = compare_policies(store, study, a, b)
                if tests.empty:
                    st.caption("Neither policy has test epochs yet.")
                else:
                    st.dataframe(tests, hide_index=True)
                    times = tests[tests["measure"] == "time_per_epoch_s (s)"]
                    long = times.melt(
                        id_vars=["subject"],
                        value_vars=[label(a), label(b)],
                        var_name="policy",
                        value_name="time per epoch (s)",
                    )
                    st.bar_chart(long, x="subject", y="time per epoch (s)", color="policy", stack=False, height=220)
                st.dataframe(diffs, hide_index=True)

# ---- import -------------------------------------------------------------------------------------
with st.container(border=True):
    st.subheader("Import a policy file")
    st.caption(
        "An export file (a zip with policy.pt and metadata.json, as exported above or by "
        "another store). Its checksum is verified before anything is written."
    )
    subjects = [s["code"] for s in store.list_subjects(study)]
    up = st.file_uploader("Policy export (.zip)", type=["zip"], key="import-file")
    owner = st.selectbox("Policy of subject", subjects, key="import-subject") if subjects else None
    clicked = st.button("Import", key="import", disabled=up is None or owner is None)
    if clicked and up is not None and owner is not None:  # disabled until both are there
        try:
            new = import_policy_bytes(store, up.getvalue(), up.name, owner, study)
        except Exception as e:
            st.error(f"Not imported: {e}")
        else:
            flash(f"Imported policy {new[:8]} as a policy of {owner}.")
            st.rerun()
