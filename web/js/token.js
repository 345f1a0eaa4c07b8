// The write-token prompt: a small modal dialog, shown when the server answers 401.

export function askTokenDialog(reason) {
  const dialog = document.getElementById('token-dialog');
  const input = document.getElementById('token-input');
  const why = document.getElementById('token-why');
  why.textContent = reason === 'rejected'
    ? 'The server did not accept that token. Enter the write token again.'
    : 'This server needs a write token for commands. It is kept for this browser tab only.';
  input.value = '';
  dialog.returnValue = '';
  return new Promise((resolve) => {
    dialog.addEventListener('close', () => {
      resolve(dialog.returnValue === 'ok' && input.value ? input.value : null);
    }, { once: true });
    dialog.showModal();
    input.focus();
  });
}
